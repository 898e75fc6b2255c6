"""The planner: a daemon thread of the server that proposes the next wafers, off the request path.

Every server process runs one (``Settings.planner_enabled``). A pass (:meth:`Planner.run_once`) plans
each active campaign that has no open wafer (``planning.plan_pending``). The thread runs a pass when
a write of this process ended a wafer (``ServiceContext.wake_planner``) and otherwise every
``interval_s``, which is how it picks up wafers that ended on another replica, a crash between a
wafer's completion and its successor's proposal, and imported campaigns. Replicas coordinate through
the database only (see ``service.planning``), so each wafer is proposed exactly once.

A campaign whose optimizer failed is retried after ``retry_s`` rather than at every pass.
"""

from __future__ import annotations

import logging
import threading
import time

from service import planning
from service.context import ServiceContext

log = logging.getLogger(__name__)


class Planner:
    """Background planner.

    Args:
        ctx: The server's runtime (its ``planner_wakeup`` event starts a pass at once).
        interval_s: Period between two sweeps when nothing wakes it.
        retry_s: Wait before a campaign whose proposal failed is tried again.
    """

    def __init__(self, ctx: ServiceContext, *, interval_s: float, retry_s: float = 30.0) -> None:
        self.ctx = ctx
        self.interval_s = interval_s
        self.retry_s = retry_s
        self.passes = 0
        self.proposed = 0
        self._failed_until: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def run_once(self) -> int:
        """One pass: propose the next wafer of every campaign that needs one (or complete it).

        Returns:
            Number of wafers this pass proposed.
        """
        now = time.monotonic()
        self._failed_until = {c: t for c, t in self._failed_until.items() if t > now}
        proposed, failed = planning.plan_pending(self.ctx, skip=frozenset(self._failed_until))
        for campaign_id in failed:
            self._failed_until[campaign_id] = now + self.retry_s
        self.passes += 1
        self.proposed += proposed
        return proposed

    def _loop(self) -> None:
        wakeup = self.ctx.planner_wakeup
        while not self._stop.is_set():
            wakeup.wait(self.interval_s)
            wakeup.clear()  # before the pass: a wafer ending during it wakes the next one
            if self._stop.is_set():
                return
            try:
                self.run_once()
            except Exception:  # keep planning after a transient DB outage
                log.exception("planner pass failed")

    def start(self) -> None:
        """Start the daemon thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="fabloop-planner", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the thread to stop and wait for it (a pass in progress finishes first)."""
        self._stop.set()
        self.ctx.planner_wakeup.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
