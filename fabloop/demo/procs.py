"""Child processes of the demo: each in its own process group, all stopped on exit, Ctrl-C or SIGTERM.

Three layers make sure nothing outlives the demo:

1. :meth:`Children.stop_all` (SIGTERM to each process group, wait, then SIGKILL), called from a
   ``finally`` block of the demo and registered with :mod:`atexit`;
2. SIGINT/SIGTERM/SIGHUP handlers that turn the signal into :class:`Interrupted`, so the ``finally``
   block runs (the children are in their own sessions, so a terminal's Ctrl-C reaches only the demo);
3. on Linux, ``PR_SET_PDEATHSIG``: the kernel SIGKILLs a child whose parent died (even by ``kill -9``),
   so a crashed demo does not leave a server holding its port.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType

#: Environment of every child: one BLAS thread each (the demo machine may have 2 cores).
THREAD_ENV = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}

_PR_SET_PDEATHSIG = 1


class Interrupted(Exception):
    """Raised in the main thread when the demo receives SIGINT, SIGTERM or SIGHUP."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _die_with_parent() -> None:  # pragma: no cover - runs in the forked child
    """``preexec_fn``: ask the kernel to SIGKILL this child when the demo process dies."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass


class Child:
    """One child process in its own session (process group), output appended to ``log_path``.

    Args:
        name: Short name for messages.
        argv: Command line.
        log_path: File receiving stdout and stderr.
        env: Extra environment variables (added to the demo's environment and :data:`THREAD_ENV`).
        stop_timeout_s: How long :meth:`stop` waits after SIGTERM before SIGKILL.
    """

    def __init__(
        self,
        name: str,
        argv: list[str],
        log_path: Path,
        *,
        env: dict[str, str] | None = None,
        stop_timeout_s: float = 10.0,
    ) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self.env = {**os.environ, **THREAD_ENV, **(env or {})}
        self.stop_timeout_s = stop_timeout_s
        self.popen: subprocess.Popen[bytes] | None = None
        self._reaped = False

    def start(self) -> Child:
        """Start the process."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.popen = subprocess.Popen(
                self.argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=self.env,
                start_new_session=True,
                preexec_fn=_die_with_parent if sys.platform == "linux" else None,
            )
        return self

    @property
    def pid(self) -> int | None:
        """Process id (also the process-group id), or ``None`` before :meth:`start`."""
        return self.popen.pid if self.popen is not None else None

    def alive(self) -> bool:
        """Whether the process is still running."""
        return self.popen is not None and self.popen.poll() is None

    def returncode(self) -> int | None:
        """Exit status once it ended."""
        return self.popen.poll() if self.popen is not None else None

    def _signal_group(self, sig: int) -> None:
        if self.popen is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, sig)

    def terminate(self) -> None:
        """Send SIGTERM to the process group (no wait)."""
        if self.alive() and not self._reaped:
            self._signal_group(signal.SIGTERM)

    def stop(self, timeout_s: float | None = None) -> int | None:
        """SIGTERM the group, wait up to ``timeout_s``, then SIGKILL it; always reaps the process."""
        if self.popen is None:
            return None
        if self._reaped:  # never signal a process group id that may have been reused since
            return self.popen.poll()
        if self.popen.poll() is None:
            self._signal_group(signal.SIGTERM)
            try:
                self.popen.wait(timeout=self.stop_timeout_s if timeout_s is None else timeout_s)
            except subprocess.TimeoutExpired:
                pass
        # Whatever is left of the group (the leader may have exited first) goes too.
        self._signal_group(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=5)
        self._reaped = self.popen.poll() is not None
        return self.popen.poll()

    def log_tail(self, n_chars: int = 2000) -> str:
        """The end of the process's log."""
        try:
            return self.log_path.read_text(errors="replace")[-n_chars:]
        except OSError:
            return ""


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
