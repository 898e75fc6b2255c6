"""The lease of one claim, kept alive by a background heartbeat thread.

The server grants a lease of ``lease_s`` seconds with a fencing ``epoch`` and asks for a heartbeat every
``heartbeat_s`` (lease / 3). :class:`Heartbeater` renews it from its own thread; a 409 (or 401/403/404)
means the lease is gone: :attr:`Lease.lost` is set at once and the robot's ``cancel`` event fires, so
the tuning loop stops without posting again. While the server is unreachable the heartbeat is retried
every fraction of ``heartbeat_s`` (with jitter), so a short outage does not cost the lease.
"""

from __future__ import annotations

import logging
import random
import threading
import time

from workers.client import ClientError, LeaseLost, ServerUnavailable, ServiceClient
from workers.logs import emit


class Lease:
    """What the worker knows about one claim's lease.

    Args:
        claim_id: The claim.
        epoch: Its fencing epoch (every write carries it).
        lease_s: Lease length, s.
        heartbeat_s: Heartbeat period, s.
        cancel: Set when the lease is lost (shared with the evaluator and the retry loops).
    """

    def __init__(
        self, *, claim_id: int, epoch: int, lease_s: float, heartbeat_s: float, cancel: threading.Event
    ) -> None:
        self.claim_id = claim_id
        self.epoch = epoch
        self.lease_s = float(lease_s)
        self.heartbeat_s = max(0.05, float(heartbeat_s))
        self.cancel = cancel
        self.lost = threading.Event()
        #: Set just before ``complete``/``release``: a heartbeat crossing them may get 409 and that is fine.
        self.closing = threading.Event()
        self.lost_reason = ""
        self._lock = threading.Lock()
        #: ``time.monotonic()`` when the last successful renewal was *sent* (a safe lower bound).
        self.renewed_at = time.monotonic()

    def renewed(self, sent_at: float) -> None:
        """Record a successful renewal sent at ``sent_at`` (monotonic)."""
        with self._lock:
            self.renewed_at = max(self.renewed_at, sent_at)

    def lose(self, reason: str) -> None:
        """Mark the lease lost (idempotent) and cancel the robot's work."""
        with self._lock:
            first = not self.lost.is_set()
            if first:
                self.lost_reason = reason
                self.lost.set()
        self.cancel.set()
        if first:
            emit(logging.WARNING, "lease_lost", claim_id=self.claim_id, epoch=self.epoch, reason=reason[:300])

    def age_s(self) -> float:
        """Seconds since the last renewal was sent."""
        return time.monotonic() - self.renewed_at

    def fresh(self) -> bool:
        """Whether the lease was renewed recently enough to start an experiment without asking again.

        Fresh means renewed within two heartbeat periods, which leaves at least a third of the lease.
        """
        return not self.lost.is_set() and self.age_s() < min(2 * self.heartbeat_s, 0.67 * self.lease_s)


class Heartbeater(threading.Thread):
    """Renews ``lease`` every ``heartbeat_s`` until stopped or the lease is lost.

    Args:
        client: The service client.
        lease: The lease to renew.
        timeout_s: Per-request timeout, s (below the heartbeat period).
    """

    def __init__(self, client: ServiceClient, lease: Lease, *, timeout_s: float) -> None:
        super().__init__(name=f"heartbeat-{lease.claim_id}", daemon=True)
        self.client = client
        self.lease = lease
        self.timeout_s = timeout_s
        self._stop_event = threading.Event()
        self.n_ok = 0
        self.n_failed = 0

    def stop(self) -> None:
        """Stop renewing (the thread exits within one request timeout)."""
        self._stop_event.set()

    def beat(self) -> None:
        """One heartbeat now.

        Raises:
            LeaseLost: the lease is gone (also recorded on the lease).
            ServerUnavailable: the server did not answer.
        """
        sent = time.monotonic()
        try:
            self.client.heartbeat(self.lease.claim_id, self.lease.epoch, timeout_s=self.timeout_s)
        except ServerUnavailable:
            raise
        except ClientError as exc:
            # 409 stale epoch / expired, or 401/403/404: either way this claim can write no more. While the
            # claim is being closed, a 409 only means the close won the race: the close call itself reports.
            if not self.lease.closing.is_set():
                self.lease.lose(f"heartbeat: {exc}")
            raise LeaseLost(str(exc), status=exc.status, code=exc.code) from exc
        self.lease.renewed(sent)

    def run(self) -> None:
        """Heartbeat loop (thread body)."""
        wait = self.lease.heartbeat_s
        while not self._stop_event.wait(wait) and not self.lease.lost.is_set():
            try:
                self.beat()
                self.n_ok += 1
                wait = self.lease.heartbeat_s
            except LeaseLost:
                return
            except ServerUnavailable as exc:
                self.n_failed += 1
                # Try again soon: renewing as soon as the server is back keeps the lease (RELIABILITY R5).
                wait = random.uniform(0.2, 0.5) * self.lease.heartbeat_s
                emit(
                    logging.WARNING,
                    "heartbeat_failed",
                    claim_id=self.lease.claim_id,
                    lease_age_s=round(self.lease.age_s(), 3),
                    error=str(exc)[:300],
                )
            except Exception as exc:  # a bug must not kill the thread silently while the robot runs
                self.n_failed += 1
                wait = self.lease.heartbeat_s
                emit(logging.ERROR, "heartbeat_error", claim_id=self.lease.claim_id, error=repr(exc)[:300])
