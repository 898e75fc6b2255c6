"""Child processes of the demo: each in its own process group, all stopped on exit, Ctrl-C or SIGTERM.

Three layers make sure nothing outlives the demo:

1. :meth:`Children.stop_all` (SIGTERM to each process group, wait, then SIGKILL:
   :meth:`fabloop.local.ProcessGroup.stop`), called from a ``finally`` block of the demo and registered
   with :mod:`atexit`;
2. SIGINT/SIGTERM/SIGHUP handlers that turn the signal into :class:`Interrupted`, so the ``finally``
   block runs (the children are in their own sessions, so a terminal's Ctrl-C reaches only the demo);
3. on Linux, ``PR_SET_PDEATHSIG``: the kernel SIGKILLs a child whose parent died (even by ``kill -9``),
   so a crashed demo does not leave a server holding its port.
"""

from __future__ import annotations

import atexit
import contextlib
import signal
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import FrameType

from fabloop.local import ProcessGroup


class Interrupted(Exception):
    """Raised in the main thread when the demo receives SIGINT, SIGTERM or SIGHUP."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Child(ProcessGroup):
    """One named child process of the demo, which the kernel kills if the demo dies (Linux).

    Args:
        name: Short name for messages (``server...`` for servers, which :meth:`Children.stop_all` stops
            after the workers).
        argv: Command line.
        log_path: File receiving stdout and stderr.
        env: Extra environment variables (added to the demo's environment and
            :data:`fabloop.local.THREAD_ENV`).
        stop_timeout_s: How long :meth:`stop` waits after SIGTERM before SIGKILL.
    """

    def __init__(
        self,
        name: str,
        argv: list[str],
        log_path: Path,
        *,
        env: Mapping[str, str] | None = None,
        stop_timeout_s: float = 10.0,
    ) -> None:
        super().__init__(argv, log_path, env=env, die_with_parent=True, stop_timeout_s=stop_timeout_s)
        self.name = name


class Children:
    """Every child the demo started; :meth:`stop_all` is idempotent and runs at interpreter exit."""

    def __init__(self) -> None:
        self.items: list[Child] = []
        atexit.register(self.stop_all)

    def start(self, child: Child) -> Child:
        """Start ``child`` and track it."""
        self.items.append(child)
        return child.start()

    def stop(self, children: list[Child], timeout_s: float) -> None:
        """Stop several children in parallel: SIGTERM to all, then wait for all, then SIGKILL the rest."""
        for child in children:
            child.terminate()
        deadline = time.monotonic() + timeout_s
        for child in children:
            child.stop(timeout_s=max(0.0, deadline - time.monotonic()))

    def stop_all(self) -> None:
        """Stop everything still running: workers first (they release their robots), then the server."""
        running = [c for c in self.items if c.popen is not None]
        workers = [c for c in running if not c.name.startswith("server")]
        servers = [c for c in running if c.name.startswith("server")]
        self.stop(workers, timeout_s=12.0)
        self.stop(servers, timeout_s=8.0)

    def pids(self) -> list[int]:
        """Process ids of every child started."""
        return [c.pid for c in self.items if c.pid is not None]


@contextlib.contextmanager
def interrupts_raise() -> Iterator[None]:
    """Within the block, SIGINT/SIGTERM/SIGHUP raise :class:`Interrupted` in the main thread."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        # Further signals during the cleanup are ignored: the cleanup itself is bounded.
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(s, signal.SIG_IGN)
        raise Interrupted(signum)

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    for s in previous:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
