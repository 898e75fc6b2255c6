"""A fault-injecting HTTP proxy for tests: workers talk to it, it forwards to a real ``fabloop serve``.

It listens on 127.0.0.1 (a free port), reads each HTTP/1.1 request of a keep-alive connection, names
its route (:func:`route_of`: ``claim``, ``trial``, ``heartbeat``, ``complete``, ``release`` or
``other``) and counts it. A scripted rule (:meth:`FaultProxy.inject`) picks which occurrences of a route
get a fault, deterministically (the n-th, or every n-th), never at random:

* ``lose_answer``: the request is forwarded and the server handles it, then the client's connection
  is closed before the answer is relayed (the worker sees "server disconnected");
* ``drop_request``: the connection is closed before anything reaches the server;
* ``delay``: the request waits ``delay_s`` before it is forwarded.

Every injected fault is recorded (:attr:`FaultProxy.injected`) with the server's status when it had
one, so a test can assert that each fault it scripted really happened. The proxy runs an asyncio loop
in a daemon thread and forwards with ``httpx.AsyncClient``; :meth:`FaultProxy.close` stops it. The
failure model is that of docs/reliability.md §2 (lost requests and lost answers).
"""

from __future__ import annotations

import asyncio
import re
import threading
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import httpx

from fabloop.local import free_port

FAULTS = ("lose_answer", "drop_request", "delay")

_ROUTES = (
    ("claim", re.compile(r"^/api/v1/claims/?$")),
    ("trial", re.compile(r"^/api/v1/claims/\d+/trials/?$")),
    ("heartbeat", re.compile(r"^/api/v1/claims/\d+/heartbeat/?$")),
    ("complete", re.compile(r"^/api/v1/claims/\d+/complete/?$")),
    ("release", re.compile(r"^/api/v1/claims/\d+/release/?$")),
)
#: Hop-by-hop and framing headers the proxy sets itself.
_SKIP_REQUEST = {
    "host",
    "connection",
    "keep-alive",
    "content-length",
    "transfer-encoding",
    "proxy-connection",
}
_SKIP_RESPONSE = {"connection", "keep-alive", "content-length", "transfer-encoding", "content-encoding"}


def route_of(method: str, path: str) -> str:
    """The worker protocol route of a request (only POSTs are faulted), or ``"other"``."""
    if method == "POST":
        for name, pattern in _ROUTES:
            if pattern.match(path):
                return name
    return "other"


@dataclass
class Rule:
    """Which occurrences (1-based, per route) of ``route`` get ``fault``."""

    route: str
    fault: str
    nth: frozenset[int] = frozenset()
    every: int | None = None
    delay_s: float = 0.0

    def applies(self, n: int) -> bool:
        """Whether the ``n``-th request of the route is faulted."""
        return n in self.nth or (self.every is not None and n % self.every == 0)


@dataclass
class Injection:
    """One fault that happened: the route, its occurrence, the fault, the server's status (if any)."""

    route: str
    n: int
    fault: str
    path: str
    status: int | None = None


@dataclass
class _State:
    rules: list[Rule] = field(default_factory=list)
    counts: Counter[str] = field(default_factory=Counter)
    injected: list[Injection] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


class FaultProxy:
    """Forward ``http://127.0.0.1:<port>`` to ``upstream``, with scripted faults (see the module docstring).

    Use as a context manager, or :meth:`start` and :meth:`close`. :attr:`url` is what workers are given
    as ``--server``.
    """

    def __init__(self, upstream: str, *, port: int | None = None) -> None:
        self.upstream = upstream.rstrip("/")
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._state = _State()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopped: asyncio.Event | None = None
        self._error: BaseException | None = None

    # -- scripting -------------------------------------------------------------------------------------

    def inject(
        self,
        route: str,
        fault: str,
        *,
        nth: Iterable[int] = (),
        every: int | None = None,
        delay_s: float = 0.0,
    ) -> None:
        """Fault the ``nth`` occurrences (1-based) of ``route``, and/or every ``every``-th one."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; one of {FAULTS}")
        if route not in {name for name, _ in _ROUTES} | {"other"}:
            raise ValueError(f"unknown route {route!r}")
        rule = Rule(route, fault, frozenset(nth), every, delay_s)
        with self._state.lock:
            self._state.rules.append(rule)

    def clear(self) -> None:
        """Remove every rule (requests pass untouched from now on)."""
        with self._state.lock:
            self._state.rules.clear()

    @property
    def counts(self) -> dict[str, int]:
        """Requests seen so far, per route."""
        with self._state.lock:
            return dict(self._state.counts)

    @property
    def injected(self) -> list[Injection]:
        """Faults injected so far, in order."""
        with self._state.lock:
            return list(self._state.injected)

    def injected_count(self, route: str, fault: str) -> int:
        """How many times ``fault`` hit ``route`` (lost answers only when the server had answered)."""
        return sum(
            1
            for i in self.injected
            if i.route == route and i.fault == fault and (fault != "lose_answer" or i.status is not None)
        )

    def _decide(self, route: str) -> tuple[int, Rule | None]:
        with self._state.lock:
            self._state.counts[route] += 1
            n = self._state.counts[route]
            for rule in self._state.rules:
                if rule.route == route and rule.applies(n):
                    return n, rule
            return n, None

    def _record(self, injection: Injection) -> None:
        with self._state.lock:
            self._state.injected.append(injection)

    # -- lifecycle -------------------------------------------------------------------------------------

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> FaultProxy:
        """Start listening (returns once the socket is bound)."""
        self._thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("the fault proxy did not start within 10 s")
        if self._error is not None:
            raise RuntimeError(f"the fault proxy could not start: {self._error!r}")
        return self

    def close(self) -> None:
        """Stop listening and close every connection."""
        if self._loop is not None and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)
        if self._thread is not None:
            self._thread.join(10)

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # reported by start()
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        connections: set[asyncio.Task[None]] = set()
        async with httpx.AsyncClient(base_url=self.upstream, timeout=60.0) as upstream:

            async def on_connect(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
                task = asyncio.current_task()
                assert task is not None
                connections.add(task)
                try:
                    await self._connection(upstream, reader, writer)
                except (ConnectionError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
                    pass
                finally:
                    connections.discard(task)
                    writer.transport.abort()

            server = await asyncio.start_server(on_connect, "127.0.0.1", self.port)
            self._ready.set()
            async with server:
                await self._stopped.wait()
                server.close()
                for task in list(connections):
                    task.cancel()
                await asyncio.gather(*connections, return_exceptions=True)

    # -- one connection --------------------------------------------------------------------------------

    async def _connection(
        self, upstream: httpx.AsyncClient, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        while True:
            try:
                head = await reader.readuntil(b"\r\n\r\n")
            except asyncio.IncompleteReadError:
                return  # the client closed its keep-alive connection
            lines = head.decode("latin-1").split("\r\n")
            method, target, _version = lines[0].split(" ", 2)
            headers = [tuple(h.split(":", 1)) for h in lines[1:] if ":" in h]
            names = {k.strip().lower(): v.strip() for k, v in headers}
            if "chunked" in names.get("transfer-encoding", "").lower():
                return  # not spoken here; the workers send sized bodies
            body = await reader.readexactly(int(names.get("content-length", "0")))
            path = target.split("?", 1)[0]
            route = route_of(method, path)
            n, rule = self._decide(route)
            if rule is not None and rule.fault == "drop_request":
                self._record(Injection(route, n, rule.fault, path))
                return
            if rule is not None and rule.fault == "delay":
                self._record(Injection(route, n, rule.fault, path))
                await asyncio.sleep(rule.delay_s)
            try:
                answer = await upstream.request(
                    method,
                    target,
                    content=body,
                    headers=[
                        (k.strip(), v.strip()) for k, v in headers if k.strip().lower() not in _SKIP_REQUEST
                    ],
                )
            except httpx.HTTPError:
                return  # the server is down: the client sees its connection closed
            if rule is not None and rule.fault == "lose_answer":
                self._record(Injection(route, n, rule.fault, path, answer.status_code))
                return
            out = [f"HTTP/1.1 {answer.status_code} {answer.reason_phrase}"]
            out += [f"{k}: {v}" for k, v in answer.headers.multi_items() if k.lower() not in _SKIP_RESPONSE]
            out.append(f"content-length: {len(answer.content)}")
            writer.write(("\r\n".join(out) + "\r\n\r\n").encode("latin-1") + answer.content)
            await writer.drain()
            if names.get("connection", "").lower() == "close":
                return
