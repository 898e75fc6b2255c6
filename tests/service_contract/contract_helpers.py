"""Helpers of the service-contract tests: the route table, whole-database snapshots, a seeded state."""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from typing import Any

from fastapi.routing import iter_route_contexts
from service_helpers import Api, small_campaign, trial_body
from sqlalchemy import func, select

from service.models import Base

#: HTTP methods every route answers implicitly (Starlette adds HEAD to GET routes).
IMPLICIT_METHODS = frozenset({"HEAD"})


def route_table(app: Any) -> set[tuple[str, str]]:
    """Every ``(method, path template)`` the app serves, flattened across included routers."""
    out: set[tuple[str, str]] = set()
    for route in iter_route_contexts(app.routes):
        methods = route.methods or set()
        path = route.path
        if path is None:
            continue
        for method in methods:
            if method not in IMPLICIT_METHODS:
                out.add((method, path))
    return out


def table_counts(api: Api) -> dict[str, int]:
    """Row count of every table of the schema."""

    def read(session: Any) -> dict[str, int]:
        return {
            t.name: int(session.scalar(select(func.count()).select_from(t)) or 0)
            for t in Base.metadata.sorted_tables
        }

    return api.ctx.db.read(read)


def db_snapshot(api: Api) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table, ordered by primary key (small test databases only).

    Comparing two snapshots proves that a refused request changed nothing: no insert, no update and
    no delete, in any table.
    """

    def read(session: Any) -> dict[str, list[tuple[Any, ...]]]:
        out = {}
        for t in Base.metadata.sorted_tables:
            rows = session.execute(select(t).order_by(*t.primary_key.columns)).all()
            out[t.name] = [tuple(r) for r in rows]
        return out

    return api.ctx.db.read(read)


def snapshot_diff(before: dict[str, list[tuple]], after: dict[str, list[tuple]]) -> dict[str, Any]:
    """The tables whose rows differ between two snapshots, with a short description of how."""
    diff = {}
    for name in before.keys() | after.keys():
        b, a = before.get(name, []), after.get(name, [])
        if b != a:
            diff[name] = {"rows_before": len(b), "rows_after": len(a)}
    return diff


@dataclass
class Seeded:
    """A database with something in every table, for tests that need real ids.

    Attributes:
        manual_campaign: A campaign fabricated by hand (its wafer 0 is ``proposed``).
        auto_campaign: An auto-fabricated campaign whose robots are ready (long lease).
        wafer_id: Wafer 0 of ``manual_campaign``.
        grant: Worker A's claim on a robot of ``auto_campaign`` with one trial posted.
        trial: The body of that posted trial.
    """

    manual_campaign: dict[str, Any]
    auto_campaign: dict[str, Any]
    wafer_id: int
    grant: dict[str, Any]
    trial: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def claim_id(self) -> int:
        """Worker A's active claim."""
        return int(self.grant["claim_id"])

    @property
    def robot_id(self) -> int:
        """The robot of worker A's claim."""
        return int(self.grant["robot"]["id"])


def seed(api: Api, *, lease_s: float = 600.0) -> Seeded:
    """Create a manual campaign, an auto-fabricated one, and worker A's claim with one trial."""
    r = api.post("/api/v1/campaigns", small_campaign(name="manual", auto_fabricate=False, strategy="random"))
    assert r.status_code == 201, r.text
    manual = r.json()
    wafers = api.get(f"/api/v1/campaigns/{manual['id']}/wafers").json()["items"]
    r = api.post(
        "/api/v1/campaigns",
        small_campaign(name="auto", strategy="random", wafer_capacity=12, lease_s=lease_s),
    )
    assert r.status_code == 201, r.text
    auto = r.json()
    r = api.post("/api/v1/claims", {"worker_name": "worker-a", "campaign_id": auto["id"]}, role="worker")
    assert r.status_code == 201, r.text
    grant = r.json()
    body = trial_body(grant, 0, 1.0, phase="init")
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", body, role="worker")
    assert r.status_code == 201, r.text
    return Seeded(
        manual_campaign=manual, auto_campaign=auto, wafer_id=wafers[0]["id"], grant=grant, trial=body
    )


def new_trial_id() -> str:
    """A fresh client trial id."""
    return str(uuid.uuid4())
