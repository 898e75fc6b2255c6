"""A live line per worker slot on stderr (rich): robot, trial i of N, best reward so far.

Shown only when stderr is a terminal; otherwise the structured logs carry the same information and
:class:`SlotProgress` does nothing.
"""

from __future__ import annotations

import threading
from typing import Any


class SlotProgress:
    """One rich progress bar per slot.

    Args:
        n_slots: Parallel robots of this worker.
        enabled: Show the lines (still only on a terminal).
    """

    def __init__(self, n_slots: int, *, enabled: bool = True) -> None:
        self._lock = threading.Lock()
        self._progress: Any = None
        self._tasks: dict[int, Any] = {}
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        console = Console(stderr=True)
        if not console.is_terminal:
            return
        self._progress = Progress(
            TextColumn("{task.fields[slot]}"),
            TextColumn("{task.description}"),
            BarColumn(bar_width=20),
            MofNCompleteColumn(),
            TextColumn("best {task.fields[best]}"),
            TimeElapsedColumn(),
            console=console,
            transient=False,
        )
        for slot in range(n_slots):
            self._tasks[slot] = self._progress.add_task("idle", total=None, slot=f"[{slot}]", best="-")

    @property
    def console(self) -> Any:
        """The rich console in use, or ``None`` when the display is off."""
        return None if self._progress is None else self._progress.console

    def start(self) -> None:
        """Begin refreshing the display."""
        if self._progress is not None:
            self._progress.start()

    def stop(self) -> None:
        """Stop refreshing and leave the last lines on screen."""
        if self._progress is not None:
            self._progress.stop()

    def update(
        self,
        slot: int,
        *,
        status: str,
        done: int | None = None,
        total: int | None = None,
        best: float | None = None,
    ) -> None:
        """Show ``status`` (e.g. ``"robot 7 trial"``) with ``done`` of ``total`` and the best reward."""
        if self._progress is None:
            return
        with self._lock:
            fields: dict[str, Any] = {"best": "-" if best is None else f"{best:.4g}"}
            if total is None:  # idle: an empty bar
                done, total = 0, 1
            self._progress.update(
                self._tasks[slot], description=status, completed=done or 0, total=total, **fields
            )
