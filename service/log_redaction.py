"""Keep secrets out of the access log: query-string values that look like credentials are redacted.

fabloop takes tokens in the ``Authorization`` header only, but a script or a browser bookmark may still
send one in a query string (``/api/v1/campaigns?token=fbl_...``); uvicorn's access log writes the full
path, so the token would sit in plain text in the server's log. :class:`RedactQueryTokens`, installed on
the ``uvicorn.access`` logger by :func:`service.main.create_app`, rewrites such values to ``[redacted]``
before the line is formatted: any value of a parameter whose name suggests a credential, and any value
that starts with the token prefix, whatever its name.
"""

from __future__ import annotations

import logging
import re
from urllib.parse import parse_qsl, quote, urlsplit, urlunsplit

#: Parameter names (lower case, substring match) whose values are always redacted.
SECRET_NAMES = ("token", "key", "secret", "password", "passwd", "auth", "session", "csrf")
#: Written in place of a redacted value.
REDACTED = "[redacted]"
_TOKEN = re.compile(r"fbl_[A-Za-z0-9_\-]+")


def redact_path(path: str) -> str:
    """``path`` (with its query string) with credential-like query values replaced by ``[redacted]``."""
    parts = urlsplit(path)
    if not parts.query:
        return _TOKEN.sub(REDACTED, path)
    pairs = []
    for name, value in parse_qsl(parts.query, keep_blank_values=True):
        secret = any(s in name.lower() for s in SECRET_NAMES) or value.startswith("fbl_")
        pairs.append(f"{quote(name, safe='')}={REDACTED if secret else quote(value, safe='')}")
    return urlunsplit(parts._replace(path=_TOKEN.sub(REDACTED, parts.path), query="&".join(pairs)))


class RedactQueryTokens(logging.Filter):
    """A filter for ``uvicorn.access`` records (args ``(client, method, path, http_version, status)``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and len(args) >= 3 and isinstance(args[2], str):
            record.args = (*args[:2], redact_path(args[2]), *args[3:])
        return True


def install() -> None:
    """Add the filter to the ``uvicorn.access`` logger once (idempotent)."""
    access = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, RedactQueryTokens) for f in access.filters):
        access.addFilter(RedactQueryTokens())
