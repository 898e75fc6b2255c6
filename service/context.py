"""What every use case needs: the database, the clock and the settings of this process."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

from service.clock import Clock
from service.config import Settings
from service.db import Database


@dataclass(frozen=True)
class ServiceContext:
    """The runtime of one server process (built once by ``create_app``).

    Attributes:
        db: Transaction runner over the (write, read) engines.
        clock: Time source (a :class:`~service.clock.FakeClock` in lease tests).
        settings: The process settings.
        cache: Process-local cache (resolved tokens, for ``auth.TOKEN_CACHE_TTL_S``; controller spaces).
        planner_wakeup: Set by a use case whose write ended a wafer, so this process's planner plans the
            next one at once instead of at its next sweep.
    """

    db: Database
    clock: Clock
    settings: Settings
    cache: dict[Any, Any] = field(default_factory=dict)
    planner_wakeup: threading.Event = field(default_factory=threading.Event)

    def wake_planner(self) -> None:
        """Ask this process's planner for a pass now (the write that needs it has committed)."""
        self.planner_wakeup.set()
