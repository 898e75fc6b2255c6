"""Per-token request rate limit: a token bucket per API token, in this server process.

Each authenticated token has a bucket of ``burst`` requests that refills at ``rate_per_s``; a request
takes one, and a request finding the bucket empty is answered 429 ``rate_limited`` with
``Retry-After`` (whole seconds, at least 1) before its route runs, so it writes nothing. Buckets are
created only for tokens that authenticated (an unknown or revoked token is a 401 and gets no bucket),
so their number is bounded by the live tokens. The state is per process: with N server replicas a
token may send N times the rate (docs/reliability.md §5).

The bucket reads its own monotonic clock (injectable, so tests move time by hand instead of
sleeping), not the service clock: lease tests freeze that one.

Where: :class:`RateGuard`, an ASGI middleware in front of the app, takes the request from the bucket
of a token the process has resolved in the last second (``auth.peek_cached``) and answers an empty
bucket itself, before routing, body checks or the thread pool, and holds the refusal for up to
``rate_limit_hold_s`` first, so a flood's refusals cost the server little and its connections wait.
A token not in that cache is taken from its bucket by ``deps.get_principal`` right after it
authenticates (once per request either way). ``/health`` and dashboard sessions (no bearer header)
are never limited.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi.responses import JSONResponse

from service import auth
from service.context import ServiceContext
from service.errors import RateLimited

#: The ASGI scope key where :class:`RateGuard` notes the token it already took a request from.
CHECKED = "fabloop.rate_checked"


class TokenBuckets:
    """Token buckets keyed by token id (thread-safe).

    Args:
        rate_per_s: Refill rate, requests per second; ``0`` turns the limit off.
        burst: Bucket size: requests a token may send at once after a quiet spell.
        clock: Monotonic seconds (default :func:`time.monotonic`).
    """

    def __init__(self, rate_per_s: float, burst: int, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.clock = clock
        self._lock = threading.Lock()
        #: token id -> (tokens left, when last refilled)
        self._buckets: dict[int, tuple[float, float]] = {}

    @property
    def enabled(self) -> bool:
        """Whether requests are limited at all."""
        return self.rate_per_s > 0

    def take(self, token_id: int) -> float:
        """Take one request from the token's bucket.

        Returns:
            0.0 when the request may go on, else the seconds until the bucket holds one again.
        """
        if not self.enabled:
            return 0.0
        now = self.clock()
        with self._lock:
            tokens, at = self._buckets.get(token_id, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - at) * self.rate_per_s)
            if tokens >= 1.0:
                self._buckets[token_id] = (tokens - 1.0, now)
                return 0.0
            self._buckets[token_id] = (tokens, now)
            return (1.0 - tokens) / self.rate_per_s

    def check(self, token_id: int) -> None:
        """:meth:`take`, raising when the bucket is empty.

        Raises:
            RateLimited: 429 ``rate_limited`` with ``retry_after_s`` (ceil of the wait, at least 1).
        """
        wait = self.take(token_id)
        if wait > 0:
            retry = max(1, math.ceil(wait))
            raise RateLimited(
                f"this token sent more than {self.rate_per_s:g} requests/s (bursts of {self.burst}; "
                f"FABLOOP_RATE_LIMIT_PER_S, FABLOOP_RATE_LIMIT_BURST); retry after {retry} s",
                detail={"rate_per_s": self.rate_per_s, "burst": self.burst, "retry_after_s": retry},
                retry_after_s=retry,
            )

    def __len__(self) -> int:
        """How many tokens have a bucket (only tokens that authenticated)."""
        with self._lock:
            return len(self._buckets)


class RateGuard:
    """ASGI middleware: 429 ``rate_limited`` for a cached token whose bucket is empty (see the module).

    Args:
        app: The wrapped ASGI app.
        ctx: The runtime (its token cache and clock).
        buckets: This process's buckets.
        hold_s: How long a refusal is held before it is sent (at most the wait it announces): a
            flooding client's connections wait instead of sending again at once, so its refusals
            cost the event loop a sleep, not a request each (``Settings.rate_limit_hold_s``).
        in_flight: Requests of one token run at once (``0``: no cap); the others wait their turn here,
            without a thread or a connection, so a flood's admitted writes do not all contend with
            other tokens' at once (``Settings.rate_limit_in_flight``).
    """

    def __init__(
        self,
        app: Callable[..., Awaitable[None]],
        *,
        ctx: ServiceContext,
        buckets: TokenBuckets,
        hold_s: float = 0.0,
        in_flight: int = 0,
    ) -> None:
        self.app = app
        self.ctx = ctx
        self.buckets = buckets
        self.hold_s = hold_s
        self.in_flight = in_flight
        #: token id -> the semaphore of its requests in flight (made on the event loop, for tokens that
        #: authenticated only).
        self._running: dict[int, asyncio.Semaphore] = {}
        self._loop: asyncio.AbstractEventLoop | None = None

    async def __call__(
        self, scope: dict[str, Any], receive: Callable[..., Any], send: Callable[..., Any]
    ) -> None:
        if scope["type"] == "http" and self.buckets.enabled and scope.get("path", "").startswith("/api/"):
            header = next((v for k, v in scope.get("headers", []) if k.lower() == b"authorization"), None)
            principal = None
            if header is not None:
                principal = auth.peek_cached(
                    self.ctx.cache, header.decode("latin-1"), now=self.ctx.clock.now()
                )
            if principal is not None:
                try:
                    self.buckets.check(principal.token_id)
                except RateLimited as exc:
                    if self.hold_s > 0:
                        await asyncio.sleep(min(self.hold_s, float(exc.retry_after_s)))
                    body = {"code": exc.code, "message": exc.message, "detail": exc.detail}
                    response = JSONResponse(
                        status_code=exc.status, content=body, headers={"Retry-After": str(exc.retry_after_s)}
                    )
                    await response(scope, receive, send)
                    return
                scope[CHECKED] = principal.token_id
                if self.in_flight > 0:
                    loop = asyncio.get_running_loop()
                    if loop is not self._loop:  # a semaphore belongs to one event loop
                        self._loop, self._running = loop, {}
                    running = self._running.get(principal.token_id)
                    if running is None:
                        running = self._running[principal.token_id] = asyncio.Semaphore(self.in_flight)
                    async with running:
                        await self.app(scope, receive, send)
                    return
        await self.app(scope, receive, send)
