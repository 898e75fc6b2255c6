"""The real server behind the test-facing handle of :class:`worker_fakes.FakeService`.

The worker-client tests run once against the in-memory fake and once against this: the app of
``service.main`` served by uvicorn in a thread on a fresh SQLite database, with a fake clock (so a
"stolen" lease is the clock moving past it and the reaper's pass) and no reaper or planner thread. The
faults the tests inject (the server down, answers lost after the request was handled) are injected in
the HTTP transport between the client and the server, the same way for both.
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from fabloop.local import create_tokens, serve_in_thread
from service import claims as claim_cases
from service.clock import FakeClock
from service.config import Settings
from service.main import create_app
from service.migrate import upgrade
from service.models import Campaign, Claim, ControllerTrial, Robot
from service.planning import insert_wafer
from service.repository import get
from service.schemas import EVALUATOR_KINDS as EVERY_EVALUATOR  # helpers' campaigns admit every kind


class _FaultTransport(httpx.BaseTransport):
    """Forwards to the real server, records every answer, and injects the handle's faults."""

    def __init__(self, handle: RealService) -> None:
        self.handle = handle
        self.inner = httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        h = self.handle
        path = request.url.path
        if time.monotonic() < h.down_until:
            if h.down_as_connect_error:
                raise httpx.ConnectError("connection refused", request=request)
            response = httpx.Response(503, json={"code": "database_unavailable", "message": "down"})
        else:
            response = self.inner.handle_request(request)
            if request.method == "POST" and path.endswith(h.lose_route) and h.lose_answers > 0:
                response.read()  # handled and stored; the answer is lost on the way back
                h.lose_answers -= 1
                response = httpx.Response(503, json={"code": "unavailable", "message": "answer lost"})
        with h.lock:
            h.requests.append((request.method, path, response.status_code))
        return response

    def close(self) -> None:
        self.inner.close()


class RealService:
    """The real app with the fake's handle: ``add_robot``, ``add_trial``, ``steal``, ``go_down``,
    ``lose_answers`` (on ``lose_route``), ``count``, ``trials``, ``n_claims`` and ``robot_status``.

    Args:
        workdir: Where the SQLite file goes.
    """

    lease_s: float = 2.0
    trials_per_robot: int = 4
    n_init: int = 2

    def __init__(self, workdir: Path) -> None:
        self.db_url = f"sqlite:///{workdir / 'real.db'}"
        upgrade(self.db_url)
        self.clock = FakeClock()
        self.app = create_app(
            Settings(database_url=self.db_url, reaper_enabled=False, planner_enabled=False), clock=self.clock
        )
        tokens = create_tokens(
            self.db_url,
            {"staff": ("staff", "staff"), "worker": ("worker", "worker-a"), "thief": ("worker", "thief")},
            now=self.clock.now(),
        )
        self.token, self._staff, self._thief = tokens["worker"], tokens["staff"], tokens["thief"]
        self.requests: list[tuple[str, str, int]] = []
        self.lock = threading.Lock()
        self.down_until = 0.0
        self.down_as_connect_error = False
        self.lose_answers = 0
        #: The POST route (path suffix) whose answers ``lose_answers`` loses.
        self.lose_route = "/trials"
        self._stack = contextlib.ExitStack()
        self.url = self._stack.enter_context(serve_in_thread(self.app))
        self._campaign_id: int | None = None

    def close(self) -> None:
        self._stack.close()

    @property
    def ctx(self) -> Any:
        return self.app.state.ctx

    def _as(self, token: str) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)

    # ------------------------------------------------------------------------------------------ setup

    def add_robot(self, robot_id: int, morphology: list[float] | None = None) -> None:
        """A ready robot (campaign 1's wafer 0 for the first; a further wafer of it for each next one)."""
        morphology = morphology or [1.0, 1.0, 1.0]
        if self._campaign_id is None:
            body = {
                "name": "worker-client",
                "strategy": "hpc-bbo",
                "wafer_capacity": 1,
                "wafer_budget": 10,
                "trials_per_robot": self.trials_per_robot,
                "n_init_controllers": self.n_init,
                "seed": 7,
                "auto_fabricate": True,
                "lease_s": self.lease_s,
                "max_attempts": 3,
                "evaluators": list(EVERY_EVALUATOR),
                "results_fidelity": "any",  # their workers post simulated trials: every trial counts
            }
            with self._as(self._staff) as staff:
                r = staff.post("/api/v1/campaigns", json=body)
                assert r.status_code == 201, r.text
                self._campaign_id = r.json()["id"]
                robot = staff.get(f"/api/v1/campaigns/{self._campaign_id}/wafers").json()["items"][0][
                    "robots"
                ][0]
            assert robot["id"] == robot_id, (robot, robot_id)
            return
        campaign_id = self._campaign_id

        def write(session: Any) -> int:
            campaign = get(session, Campaign, campaign_id, lock=True)
            index = len(campaign.wafers)
            wafer = insert_wafer(
                session, campaign, index=index, morphologies=[morphology], now=self.clock.now(), actor="test"
            )
            session.flush()
            return wafer.robots[0].id

        new_id = self.ctx.db.write(write)
        assert new_id == robot_id, (new_id, robot_id)

    def add_trial(self, robot_id: int, index: int, controller: list[float], reward: float) -> dict[str, Any]:
        """A trial stored earlier (staff's manual trial on the ready robot: the robot's next index)."""
        body = {"controller": controller, "reward": reward, "phase": "init", "operator": "earlier"}
        with self._as(self._staff) as staff:
            r = staff.post(f"/api/v1/robots/{robot_id}/trials", json=body)
        assert r.status_code == 201 and r.json()["index"] == index, r.text
        return r.json()

    def client(self) -> httpx.Client:
        return httpx.Client(transport=_FaultTransport(self), base_url=self.url)

    # ------------------------------------------------------------------------------------------ faults

    def go_down(self, seconds: float) -> None:
        self.down_until = time.monotonic() + seconds

    def steal(self, robot_id: int) -> None:
        """The claim's lease lapses, the reaper re-queues the robot and another worker claims it."""
        self.clock.advance(self.lease_s + 1)
        assert claim_cases.reap_expired(self.ctx) >= 1
        with self._as(self._thief) as thief:
            r = thief.post("/api/v1/claims", json={"worker_name": "thief"})
        assert r.status_code == 201 and r.json()["robot"]["id"] == robot_id, r.text

    # ------------------------------------------------------------------------------------------ reads

    @property
    def trials(self) -> list[Any]:
        """Every stored trial."""
        return self.ctx.db.read(lambda s: list(s.query(ControllerTrial).all()))

    def n_claims(self) -> int:
        """Claims ever made."""
        return self.ctx.db.read(lambda s: s.query(Claim).count())

    def robot_status(self, robot_id: int) -> str:
        return str(self.ctx.db.read(lambda s: get(s, Robot, robot_id).status))

    def count(self, method: str, suffix: str, status: int | None = None) -> int:
        with self.lock:
            return sum(
                1
                for m, p, s in self.requests
                if m == method and p.endswith(suffix) and (status is None or s == status)
            )
