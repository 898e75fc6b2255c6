"""Capped exponential backoff with full jitter for idempotent calls (tenacity).

Only :class:`~workers.client.ServerUnavailable` is retried: a network error, a timeout, 5xx, 429 or 408;
a ``Retry-After`` the server sent is waited at least.
A 409 (:class:`~workers.client.LeaseLost`) or any other 4xx is raised at once. The caller passes the
*same* request each attempt (the trial's ``trial_id`` is its idempotency key), so a retry after a lost
answer returns the row the server already stored.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TypeVar

from tenacity import RetryCallState, Retrying, retry_if_exception_type, wait_random_exponential

from workers.client import ServerUnavailable
from workers.logs import emit

T = TypeVar("T")

#: First backoff step, s; the wait before attempt n is uniform in [0, min(cap, base * 2**n)].
BACKOFF_BASE_S = 0.25
#: Longest server ``Retry-After`` honoured, s.
RETRY_AFTER_MAX_S = 60.0


def call_with_retry(
    fn: Callable[[], T],
    *,
    what: str,
    backoff_max_s: float,
    interrupt: threading.Event | None = None,
    deadline_s: float | None = None,
    extra: dict[str, object] | None = None,
) -> T:
    """Call ``fn`` until it stops raising :class:`ServerUnavailable`.

    Args:
        fn: The idempotent call (no arguments; bind them with a closure).
        what: Name of the call for the logs (``"claim"``, ``"post_trial"``...).
        backoff_max_s: Cap of one wait, s.
        interrupt: When set, the current wait ends early and no further attempt is made.
        deadline_s: Give up after this many seconds in total (``None``: never).
        extra: Fields added to the ``server_unavailable`` log events.

    Returns:
        What ``fn`` returned.

    Raises:
        ServerUnavailable: the last error, when interrupted or past the deadline.
        ClientError: any other error of ``fn``, at once.
    """
    started = time.monotonic()

    def _stop(state: RetryCallState) -> bool:
        if interrupt is not None and interrupt.is_set():
            return True
        return deadline_s is not None and time.monotonic() - started >= deadline_s

    def _sleep(seconds: float) -> None:
        if deadline_s is not None:
            seconds = min(seconds, max(0.0, deadline_s - (time.monotonic() - started)))
        if interrupt is not None:
            interrupt.wait(seconds)
        else:
            time.sleep(seconds)

    def _before_sleep(state: RetryCallState) -> None:
        exc = state.outcome.exception() if state.outcome else None
        wait = state.next_action.sleep if state.next_action else 0.0
        emit(
            logging.WARNING,
            "server_unavailable",
            call=what,
            attempt=state.attempt_number,
            wait_s=round(wait, 3),
            error=str(exc)[:300],
            **(extra or {}),
        )

    backoff = wait_random_exponential(multiplier=BACKOFF_BASE_S, max=backoff_max_s)

    def _wait(state: RetryCallState) -> float:
        # The server's Retry-After (a 429 claim cap, a 503) is a floor under the jittered backoff.
        exc = state.outcome.exception() if state.outcome else None
        hint = getattr(exc, "retry_after_s", None)
        base = float(backoff(state))
        return max(base, min(float(hint), RETRY_AFTER_MAX_S)) if hint else base

    retrying = Retrying(
        retry=retry_if_exception_type(ServerUnavailable),
        wait=_wait,
        stop=_stop,
        sleep=_sleep,
        before_sleep=_before_sleep,
        reraise=True,
    )
    return retrying(fn)
