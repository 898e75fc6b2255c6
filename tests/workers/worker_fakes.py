"""An in-memory implementation of the worker protocol for unit tests (served through httpx.MockTransport).

It keeps the contract's guarantees (fencing epochs, lease expiry, idempotent trials by ``trial_id``,
409 on stale writes) so the worker loop can be tested without a database, plus fault knobs: a window of
503s or connection errors, answers lost after the write was stored, and a forced re-claim that bumps
the epoch (another worker took the robot).
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx

from service.schemas import PAPER_CONTROLLER_SPEC, PAPER_MORPHOLOGY_SPEC, Provenance, TrialReport
from workers.config import WorkerSettings
from workers.evaluators import TrialAborted, TrialEvaluator, TrialOutcome, TrialSpec
from workers.loop import RobotRun, SlotStats, StopSignal
from workers.progress import SlotProgress


def _now() -> datetime:
    return datetime.now(UTC)


@dataclass
class FakeRobot:
    id: int
    campaign_id: int
    morphology: list[float]
    status: str = "ready"
    attempts: int = 0


@dataclass
class FakeClaim:
    id: int
    robot_id: int
    epoch: int
    worker: str
    expires: float
    status: str = "active"


@dataclass
class FakeService:
    """The server side of the protocol, in memory and thread-safe.

    The lease is a wall-clock one, long by default: a test of expiry or heartbeats sets a short
    ``lease_s`` itself. (At 2 s, ``test_contextual_robot_takes_in_sibling_trials`` lost its lease in 4 of
    6 runs on a loaded machine: a niced test process beside two busy ones went 2 s without a heartbeat.)
    """

    lease_s: float = 30.0
    trials_per_robot: int = 4
    n_init: int = 2
    contextual: bool = False
    strategy: str = "hpc-bbo"
    page_size: int = 3
    token: str = "secret-token"
    robots: dict[int, FakeRobot] = field(default_factory=dict)
    claims: dict[int, FakeClaim] = field(default_factory=dict)
    trials: dict[str, dict[str, Any]] = field(default_factory=dict)
    requests: list[tuple[str, str, int]] = field(default_factory=list)
    #: Answer 503 to every request while ``time.monotonic() < down_until``.
    down_until: float = 0.0
    #: Raise httpx.ConnectError instead of answering 503 while down.
    down_as_connect_error: bool = False
    #: Handle the next N POSTs to ``lose_route``, then lose the answer (503).
    lose_answers: int = 0
    #: The POST route (path suffix) whose answers ``lose_answers`` loses.
    lose_route: str = "/trials"
    #: ``request_id`` of each claim request -> the claim it made.
    claim_requests: dict[str, int] = field(default_factory=dict)
    #: Called with (method, path) before each request is handled (tests inject stops, delays...).
    hook: Callable[[str, str], None] | None = None
    _lock: threading.RLock = field(default_factory=threading.RLock)
    _next_claim: int = 1
    _next_trial_row: int = 1

    # ------------------------------------------------------------------------------------------ setup

    def add_robot(
        self, robot_id: int, morphology: list[float] | None = None, *, campaign_id: int = 1
    ) -> FakeRobot:
        robot = FakeRobot(robot_id, campaign_id, morphology or [1.0, 1.0, 1.0])
        self.robots[robot_id] = robot
        return robot

    def add_trial(self, robot_id: int, index: int, controller: list[float], reward: float) -> dict[str, Any]:
        """Store a trial as if posted earlier (e.g. by a worker that crashed)."""
        with self._lock:
            row = self._row(robot_id, str(uuid.uuid4()), index, controller, reward, "init", "earlier")
            return row

    def transport(self) -> httpx.MockTransport:
        return httpx.MockTransport(self.handle)

    def client(self) -> httpx.Client:
        return httpx.Client(transport=self.transport(), base_url="http://fake")

    def go_down(self, seconds: float) -> None:
        self.down_until = time.monotonic() + seconds

    def steal(self, robot_id: int) -> None:
        """Another worker re-claims the robot: the current claim's epoch becomes stale."""
        with self._lock:
            for c in self.claims.values():
                if c.robot_id == robot_id and c.status == "active":
                    c.status = "expired"
            self.robots[robot_id].status = "claimed"
            self.robots[robot_id].attempts += 1
            cid = self._next_claim
            self._next_claim += 1
            self.claims[cid] = FakeClaim(
                cid, robot_id, epoch=99, worker="thief", expires=time.monotonic() + 3600
            )

    def robot_trials(self, robot_id: int) -> list[dict[str, Any]]:
        return sorted(
            (t for t in self.trials.values() if t["robot_id"] == robot_id), key=lambda t: t["index"]
        )

    def n_claims(self) -> int:
        """Claims ever made."""
        return len(self.claims)

    def robot_status(self, robot_id: int) -> str:
        return self.robots[robot_id].status

    def count(self, method: str, suffix: str, status: int | None = None) -> int:
        return sum(
            1
            for m, p, s in self.requests
            if m == method and p.endswith(suffix) and (status is None or s == status)
        )

    # ------------------------------------------------------------------------------------------ helpers

    def _row(
        self,
        robot_id: int,
        trial_id: str,
        index: int,
        controller: list[float],
        reward: float,
        phase: str,
        worker: str,
        provenance: dict[str, Any] | None = None,
        metrics: dict[str, float] | None = None,
    ) -> dict[str, Any]:
        robot = self.robots[robot_id]
        row = {
            "id": self._next_trial_row,
            "trial_id": trial_id,
            "robot_id": robot_id,
            "campaign_id": robot.campaign_id,
            "index": index,
            "controller": controller,
            "morphology": robot.morphology,
            "reward": reward,
            "phase": phase,
            "provenance": provenance or {"kind": "sim"},
            "metrics": metrics or {},
            "wall_s": 0.0,
            "worker": worker,
            "created_at": _now().isoformat(),
        }
        self._next_trial_row += 1
        self.trials[trial_id] = row
        return row

    def _settings(self) -> dict[str, Any]:
        return {
            "id": 1,
            "strategy": self.strategy,
            "morphology_space": [p.model_dump() for p in PAPER_MORPHOLOGY_SPEC],
            "controller_space": [p.model_dump() for p in PAPER_CONTROLLER_SPEC],
            "trials_per_robot": self.trials_per_robot,
            "n_init_controllers": self.n_init,
            "ucb": {
                "beta_schedule": "brochu",
                "nu": 0.1,
                "delta": 0.1,
                "sqrt_beta": 2.0,
                "paper_compat": False,
            },
            "seed": 7,
            "contextual": self.contextual,
        }

    def _robot_public(self, robot: FakeRobot) -> dict[str, Any]:
        return {
            "id": robot.id,
            "wafer_id": 1,
            "campaign_id": robot.campaign_id,
            "slot": robot.id % 5,
            "morphology": robot.morphology,
            "status": robot.status,
            "attempts": robot.attempts,
        }

    def _reap(self) -> None:
        now = time.monotonic()
        for c in self.claims.values():
            if c.status == "active" and c.expires < now:
                c.status = "expired"
                if self.robots[c.robot_id].status == "claimed":
                    self.robots[c.robot_id].status = "ready"

    def _live_claim(self, claim_id: int, epoch: int) -> FakeClaim | httpx.Response:
        self._reap()
        claim = self.claims.get(claim_id)
        if claim is None:
            return _error(404, "not_found", f"claim {claim_id}")
        if claim.epoch != epoch or claim.status != "active":
            return _error(409, "stale_epoch", f"claim {claim_id} is {claim.status} at epoch {claim.epoch}")
        return claim

    # ------------------------------------------------------------------------------------------ routes

    def handle(self, request: httpx.Request) -> httpx.Response:
        path = request.url.path
        method = request.method
        if self.hook is not None:
            self.hook(method, path)
        if time.monotonic() < self.down_until:
            self.requests.append((method, path, 0 if self.down_as_connect_error else 503))
            if self.down_as_connect_error:
                raise httpx.ConnectError("connection refused", request=request)
            return _error(503, "unavailable", "server restarting")
        if request.headers.get("Authorization") != f"Bearer {self.token}":
            response = _error(401, "unauthorized", "bad token")
        else:
            with self._lock:
                response = self._route(method, path, request)
                if method == "POST" and path.endswith(self.lose_route) and self.lose_answers > 0:
                    self.lose_answers -= 1  # handled; the answer is lost on the way back
                    response = _error(503, "unavailable", "answer lost")
        self.requests.append((method, path, response.status_code))
        return response

    def _route(self, method: str, path: str, request: httpx.Request) -> httpx.Response:
        parts = path.removeprefix("/api/v1/").split("/")
        body = json.loads(request.content) if request.content else {}
        if method == "POST" and parts == ["claims"]:
            return self._claim(body)
        if method == "GET" and len(parts) == 3 and parts[0] == "campaigns" and parts[2] == "trials":
            after = int(request.url.params.get("after", 0))
            limit = int(request.url.params.get("limit", self.page_size))
            rows = sorted((t for t in self.trials.values() if t["id"] > after), key=lambda t: t["id"])
            page = rows[:limit]
            cursor = page[-1]["id"] if page else after  # as the server: the last id, ``after`` when empty
            return httpx.Response(200, json={"items": page, "next_cursor": cursor})
        if method == "POST" and len(parts) == 3 and parts[0] == "claims":
            claim_id, action = int(parts[1]), parts[2]
            ended = {"complete": "completed", "release": "released"}.get(action)
            claim = self.claims.get(claim_id)
            if claim is not None and claim.status == ended and claim.epoch == int(body.get("epoch", 0)):
                return httpx.Response(200, json=self._robot_public(self.robots[claim.robot_id]))  # a repeat
            live = self._live_claim(claim_id, int(body.get("epoch", 0)))
            if isinstance(live, httpx.Response):
                return live
            return getattr(self, f"_{action}")(live, body)
        return _error(404, "not_found", path)

    def _grant(self, claim: FakeClaim) -> dict[str, Any]:
        robot = self.robots[claim.robot_id]
        return {
            "claim_id": claim.id,
            "epoch": claim.epoch,
            "lease_expires_at": (_now() + timedelta(seconds=claim.expires - time.monotonic())).isoformat(),
            "lease_s": self.lease_s,
            "heartbeat_s": self.lease_s / 3,
            "robot": self._robot_public(robot),
            "campaign": self._settings(),
            "trials": self.robot_trials(robot.id),
        }

    def _claim(self, body: dict[str, Any]) -> httpx.Response:
        self._reap()
        request_id = body.get("request_id")
        if request_id in self.claim_requests:
            earlier = self.claims[self.claim_requests[request_id]]
            if earlier.status != "active":
                return _error(409, "claim_request_ended", f"claim {earlier.id} is {earlier.status}")
            return httpx.Response(201, json=self._grant(earlier))
        for robot in sorted(self.robots.values(), key=lambda r: r.id):
            if robot.status == "ready":
                robot.status = "claimed"
                robot.attempts += 1
                cid = self._next_claim
                self._next_claim += 1
                epoch = robot.attempts
                self.claims[cid] = FakeClaim(
                    cid, robot.id, epoch, body.get("worker_name", "?"), time.monotonic() + self.lease_s
                )
                if request_id is not None:
                    self.claim_requests[request_id] = cid
                return httpx.Response(201, json=self._grant(self.claims[cid]))
        return httpx.Response(204)

    def _heartbeat(self, claim: FakeClaim, body: dict[str, Any]) -> httpx.Response:
        claim.expires = time.monotonic() + self.lease_s
        return httpx.Response(
            200,
            json={
                "claim_id": claim.id,
                "epoch": claim.epoch,
                "lease_expires_at": (_now() + timedelta(seconds=self.lease_s)).isoformat(),
            },
        )

    def _trials(self, claim: FakeClaim, body: dict[str, Any]) -> httpx.Response:
        report = TrialReport.model_validate(body)
        key = str(report.trial_id)
        if key in self.trials:
            stored = self.trials[key]
            if stored["controller"] != report.controller or stored["reward"] != report.reward:
                return _error(409, "idempotency_conflict", "same trial_id, different payload")
            return httpx.Response(200, json=stored)
        if any(t["index"] == report.index for t in self.robot_trials(claim.robot_id)):
            return _error(409, "trial_index_taken", f"trial index {report.index} exists")
        row = self._row(
            claim.robot_id,
            key,
            report.index,
            report.controller,
            report.reward,
            report.phase.value,
            claim.worker,
            report.provenance.model_dump(),
            report.metrics,
        )
        return httpx.Response(201, json=row)

    def _complete(self, claim: FakeClaim, body: dict[str, Any]) -> httpx.Response:
        claim.status = "completed"
        self.robots[claim.robot_id].status = "done"
        return httpx.Response(200, json=self._robot_public(self.robots[claim.robot_id]))

    def _release(self, claim: FakeClaim, body: dict[str, Any]) -> httpx.Response:
        claim.status = "released"
        self.robots[claim.robot_id].status = "failed" if body.get("failed") else "ready"
        return httpx.Response(200, json=self._robot_public(self.robots[claim.robot_id]))


def _error(status: int, code: str, message: str) -> httpx.Response:
    return httpx.Response(status, json={"code": code, "message": message})


class FakeEvaluator:
    """A smooth synthetic reward, fast; optional per-trial delay and a hook called before each trial."""

    def __init__(
        self,
        *,
        delay_s: float = 0.0,
        before: Callable[[TrialSpec], None] | None = None,
        slow_index: int | None = None,
    ) -> None:
        self.delay_s = delay_s
        self.slow_index = slow_index
        self.before = before
        self.calls: list[TrialSpec] = []
        self.closed = False

    def evaluate(self, trial: TrialSpec, *, cancel: threading.Event) -> TrialOutcome:
        self.calls.append(trial)
        if self.before is not None:
            self.before(trial)
        delay = self.delay_s if self.slow_index in (None, trial.index) else 0.0
        deadline = time.monotonic() + delay
        while time.monotonic() < deadline:
            if cancel.wait(0.01):
                raise TrialAborted("cancelled")
        u = [
            (v - p.low) / (p.high - p.low)
            for v, p in zip(trial.controller, trial.controller_space, strict=True)
        ]
        reward = 1.0 - sum((x - 0.3) ** 2 for x in u)
        return TrialOutcome(
            reward=reward,
            provenance=Provenance(kind="sim", config_hash="fake"),
            metrics={"dx": reward},
            wall_s=self.delay_s,
        )

    def close(self) -> None:
        self.closed = True


def make_settings(**overrides: object) -> WorkerSettings:
    base: dict[str, object] = dict(
        server_url="http://fake",
        token="secret-token",
        name="test-worker",
        idle_s=0.05,
        backoff_max_s=0.2,
        shutdown_grace_s=2.0,
        progress=False,
    )
    base.update(overrides)
    return WorkerSettings(**base)  # type: ignore[arg-type]


@contextmanager
def robot_run(
    client: Any,
    grant: Any,
    evaluator: TrialEvaluator,
    /,
    *,
    stop: StopSignal | None = None,
    stats: SlotStats | None = None,
    **settings: object,
) -> Iterator[RobotRun]:
    """One slot's :class:`RobotRun` of the claim ``grant`` (worker name ``w``, slot 0, no progress bar,
    a 2 s stop signal unless ``stop``; ``settings`` override :func:`make_settings`), its stop timer
    cancelled on exit."""
    stop = stop or StopSignal(2.0)
    try:
        yield RobotRun(
            client=client,
            claim=grant,
            evaluator=evaluator,
            settings=make_settings(**settings),
            stop=stop,
            worker_name="w",
            progress=SlotProgress(1, enabled=False),
            slot=0,
            stats=stats if stats is not None else SlotStats(),
        )
    finally:
        stop.cancel_timer()
