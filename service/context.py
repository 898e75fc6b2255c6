"""What every use case needs: the database, the clock and the settings of this process."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from sqlalchemy.orm import Session

from service.clock import Clock
from service.config import Settings
from service.db import Database

T = TypeVar("T")


@dataclass(frozen=True)
class ServiceContext:
    """The runtime of one server process (built once by ``create_app``).

    Attributes:
        db: Transaction runner over the (write, read) engines.
        clock: Time source (a :class:`~service.clock.FakeClock` in lease tests).
        settings: The process settings.
        cache: Process-local cache (resolved tokens, for ``auth.TOKEN_CACHE_TTL_S``; campaigns' fixed
            settings, :meth:`campaign_setting`).
        planner_wakeup: Set by a use case whose write ended a wafer, so this process's planner plans the
            next one at once instead of at its next sweep.
    """

    db: Database
    clock: Clock
    settings: Settings
    cache: dict[Any, Any] = field(default_factory=dict)
    planner_wakeup: threading.Event = field(default_factory=threading.Event)

    def campaign_setting(self, key: tuple[str, int], load: Callable[[], T]) -> T:
        """A campaign's fixed setting (one that cannot change after the campaign is created), from this
        process's cache, loaded once with ``load``; ``key`` is (setting name, campaign id)."""
        value = self.cache.get(key)
        if value is None:
            value = self.cache[key] = load()
        return value

    def wake_planner(self) -> None:
        """Ask this process's planner for a pass now (the write that needs it has committed)."""
        self.planner_wakeup.set()

    def write_then_plan(self, write: Callable[[Session], tuple[T, bool]]) -> T:
        """Run a write that may end a wafer (``write`` returns its answer and whether it did); once it
        committed, wake the planner if it did, and return the answer."""
        answer, wafer_ended = self.db.write(write)
        if wafer_ended:
            self.wake_planner()
        return answer
