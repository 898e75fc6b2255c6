"""Response headers of every dashboard answer: a strict Content-Security-Policy and friends.

``default-src 'self'`` with no ``'unsafe-inline'``: the pages load their scripts and styles from
``/dashboard/static`` only, so an injected ``<script>`` or ``onerror=`` attribute would not run even if
escaping ever failed. Images come from this server only (gait pictures are served here, never linked).
"""

from __future__ import annotations

from collections.abc import MutableMapping

from starlette.datastructures import MutableHeaders

#: The dashboard's Content-Security-Policy.
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
    "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)

#: Headers set on every dashboard response.
HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "same-origin",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Permissions-Policy": "camera=(), microphone=(), geolocation=()",
}

#: CSP of served images (nothing inside them may load or run).
IMAGE_CSP = "default-src 'none'; sandbox"


def secure(headers: MutableMapping[str, str] | MutableHeaders) -> None:
    """Add :data:`HEADERS` to a response's headers (keeping a stricter CSP already set)."""
    for name, value in HEADERS.items():
        if name == "Content-Security-Policy" and name in headers:
            continue
        headers[name] = value
