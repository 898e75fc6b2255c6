"""Helpers of the service tests: the :class:`Api` handle and a simulated worker speaking HTTP."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy import create_engine
from sqlalchemy.orm import Session

from fabloop.local import create_tokens
from service.clock import FakeClock
from service.config import Settings
from service.schemas import EVALUATOR_KINDS as EVERY_EVALUATOR  # helpers' campaigns admit every kind


@dataclass
class Api:
    """A running app with a client and one token per role (``admin``, ``staff``, ``worker``, ``worker_b``)."""

    client: TestClient
    app: Any
    clock: FakeClock
    tokens: dict[str, str] = field(default_factory=dict)

    @property
    def ctx(self) -> Any:
        """The app's ServiceContext."""
        return self.app.state.ctx

    def plan(self) -> int:
        """Run one pass of the app's planner (no planner thread runs in these tests); returns the
        number of wafers it proposed."""
        return self.app.state.planner.run_once()

    def h(self, role: str) -> dict[str, str]:
        """Authorization headers of a role's token."""
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def get(self, path: str, role: str = "staff", **kw: Any) -> Any:
        """GET as ``role``."""
        return self.client.get(path, headers=self.h(role), **kw)

    def post(self, path: str, json: Any = None, role: str = "staff", **kw: Any) -> Any:
        """POST JSON as ``role``."""
        return self.client.post(path, json=json, headers=self.h(role), **kw)


def small_campaign(**overrides: Any) -> dict[str, Any]:
    """A quick campaign body: K=3, 2 wafers, 4 trials per robot, auto-fabricated."""
    body: dict[str, Any] = {
        "name": "test-campaign",
        "strategy": "hpc-bbo-contextual",
        "wafer_capacity": 3,
        "wafer_budget": 2,
        "trials_per_robot": 4,
        "n_init_controllers": 2,
        "seed": 7,
        "auto_fabricate": True,
        "lease_s": 2.0,
        "max_attempts": 3,
        "evaluators": list(EVERY_EVALUATOR),
        "results_fidelity": "any",  # their workers post simulated trials: every trial counts
    }
    body.update(overrides)
    return body


def controller_for(settings: dict[str, Any], u: float) -> list[float]:
    """A controller inside the campaign's space, at fraction ``u`` of each range."""
    return [p["low"] + u * (p["high"] - p["low"]) for p in settings["controller_space"]]


def trial_body(
    grant: dict[str, Any], index: int, reward: float, *, phase: str = "bo", u: float = 0.5
) -> dict[str, Any]:
    """A valid TrialReport for a claim grant."""
    return {
        "epoch": grant["epoch"],
        "trial_id": str(uuid.uuid4()),
        "index": index,
        "controller": controller_for(grant["campaign"], u),
        "reward": reward,
        "phase": phase,
        "provenance": {"kind": "sim", "config_hash": "test"},
        "metrics": {"dx": reward},
        "wall_s": 0.01,
    }


def tune_robot(
    api: Api, grant: dict[str, Any], *, role: str = "worker", n: int | None = None, start: int | None = None
) -> dict[str, Any]:
    """Post ``n`` trials (default: the campaign's budget) for a grant, then complete; return the robot."""
    n = grant["campaign"]["trials_per_robot"] if n is None else n
    morph = sum(grant["robot"]["morphology"])
    start = len(grant["trials"]) if start is None else start
    for i in range(start, n):
        phase = "init" if i < grant["campaign"]["n_init_controllers"] else "bo"
        r = api.post(
            f"/api/v1/claims/{grant['claim_id']}/trials",
            trial_body(grant, i, morph + 0.1 * i, phase=phase, u=(i % 5) / 5),
            role=role,
        )
        assert r.status_code == 201, r.text
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/complete", {"epoch": grant["epoch"]}, role=role)
    assert r.status_code == 200, r.text
    return r.json()


def run_worker(api: Api, *, role: str = "worker", max_claims: int = 1000) -> int:
    """Claim and tune robots until nothing is ready, running the planner whenever nothing is (as the
    server's planner thread would); return how many were tuned."""
    tuned = 0
    for _ in range(max_claims):
        r = api.post("/api/v1/claims", {"worker_name": f"{role}-1"}, role=role)
        if r.status_code == 204:
            if api.plan():
                continue  # a new wafer: claim from it
            return tuned
        assert r.status_code == 201, r.text
        tune_robot(api, r.json(), role=role)
        tuned += 1
    raise AssertionError("worker did not run out of robots")


#: The limits off unless a test asks for them (tests/service/test_rate_limits.py): tests send requests
#: as fast as they can, and a frozen FakeClock would never age abandoned claims out of their window.
NO_LIMITS: dict[str, Any] = {"rate_limit_per_s": 0.0, "claim_abandon_limit": 0}


def make_settings(db_url: str, **overrides: Any) -> Settings:
    """Test settings: no reaper or planner thread unless asked for (tests run their passes), and no
    per-token rate limit or claim-abandon throttle unless asked for (``NO_LIMITS``)."""
    return Settings(
        **(
            {"database_url": db_url, "reaper_enabled": False, "planner_enabled": False}
            | NO_LIMITS
            | overrides
        )
    )


def add_tokens(app: Any) -> dict[str, str]:
    """Create one token per role (two workers) directly in the app's database, at the app's clock."""
    ctx = app.state.ctx
    roles = {"admin": "admin", "staff": "staff", "worker": "worker", "worker_b": "worker"}
    return create_tokens(ctx.settings.url, {k: (r, k) for k, r in roles.items()}, now=ctx.clock.now())


@contextmanager
def db_session(api: Api) -> Iterator[Session]:
    """A session on the app's database, outside the app (to look at what a request wrote)."""
    engine = create_engine(api.ctx.settings.url)
    try:
        with Session(engine) as session:
            yield session
    finally:
        engine.dispose()
