"""A pseudo-terminal for driving an operator's prompt in tests: the test types on the master end like an
operator and waits for what the terminal shows. Each wait is for a given text (bounded by ``WAIT_S``),
so nothing depends on timing. The slave end serves an in-process worker (:attr:`stdin`/:attr:`stdout`) or
a child process (:attr:`slave` as its stdin and stdout).
"""

from __future__ import annotations

import os
import threading
import time

WAIT_S = 30.0  # upper bound of a wait for the terminal; the steps never sleep for a fixed time


class Terminal:
    """The master end of a pty: what the operator sees (:meth:`expect`) and types (:meth:`type`)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        self.stdin = os.fdopen(self.slave, "r", encoding="utf-8", closefd=False)
        self.stdout = os.fdopen(os.dup(self.slave), "w", encoding="utf-8")
        self._buffer = ""
        self._cursor = 0
        self._lock = threading.Condition()
        self._closed = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                chunk = os.read(self.master, 4096)
            except OSError:
                chunk = b""
            with self._lock:
                if not chunk:
                    self._closed = True
                    self._lock.notify_all()
                    return
                self._buffer += chunk.decode("utf-8", errors="replace").replace("\r\n", "\n")
                self._lock.notify_all()

    @property
    def text(self) -> str:
        """Everything shown so far (typed input is echoed by the pty)."""
        with self._lock:
            return self._buffer

    def expect(self, needle: str) -> str:
        """Wait for ``needle`` after the last match; returns the text up to and including it."""
        deadline = time.monotonic() + WAIT_S
        with self._lock:
            while True:
                at = self._buffer.find(needle, self._cursor)
                if at >= 0:
                    seen = self._buffer[self._cursor : at + len(needle)]
                    self._cursor = at + len(needle)
                    return seen
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    raise AssertionError(
                        f"{needle!r} never shown; after the cursor:\n{self._buffer[self._cursor :][:3000]}"
                    )
                self._lock.wait(left)

    def type(self, line: str) -> None:
        os.write(self.master, line.encode() + b"\n")

    def close(self) -> None:
        self.stdout.close()
        self.stdin.close()
        os.close(self.slave)
        os.close(self.master)
