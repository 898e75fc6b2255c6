"""The lease reaper: a daemon thread of the server that re-queues lapsed claims every S seconds.

Several replicas may each run one: reaping is one conditional UPDATE per claim, so each lapsed claim
is reaped once. A robot the reaper gives up on (``needs_attention``) may end its wafer; the reaper then
wakes this process's planner (``service.planner``), which proposes the next wafer.

One bad claim never stops a pass: each claim is reaped in its own transaction, and one that cannot be
reaped is logged, counted (``failed``) and quarantined with its reason as an event (``quarantined``;
``service.claims.reap_pass``), while the pass goes on with the others.
"""

from __future__ import annotations

import logging
import threading

from service import claims
from service.context import ServiceContext

log = logging.getLogger(__name__)


class Reaper:
    """Background reaper.

    Args:
        ctx: The server's runtime.
        interval_s: Period S between passes (keep S at most a quarter of the shortest lease).
    """

    def __init__(self, ctx: ServiceContext, *, interval_s: float) -> None:
        self.ctx = ctx
        self.interval_s = interval_s
        self.passes = 0
        self.reaped = 0
        #: Claims whose reap raised, and how many of them were quarantined (totals over all passes).
        self.failed = 0
        self.quarantined = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def run_once(self) -> int:
        """One pass: reap lapsed claims. Returns how many this pass reaped."""
        result = claims.reap_pass(self.ctx)
        self.passes += 1
        self.reaped += result.reaped
        self.failed += result.failed
        self.quarantined += result.quarantined
        return result.reaped

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.run_once()
            except Exception:  # keep reaping after a transient DB outage
                log.exception("reaper pass failed")

    def start(self) -> None:
        """Start the daemon thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="fabloop-reaper", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the thread to stop and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
