"""Export documents for the import tests: a physical campaign with every robot state, the fields an
import may change (service/exports.py), and every row of the database."""

from __future__ import annotations

import copy
from typing import Any

from service_helpers import Api, controller_for, small_campaign, trial_body, tune_robot
from sqlalchemy import select

from service.clock import FakeClock
from service.exports import IMPORT_END_REASON
from service.models import Base


def every_row(api: Api) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table by primary key: what a refused import must leave as it was."""

    def read(session: Any) -> dict[str, list[tuple[Any, ...]]]:
        return {
            t.name: [tuple(r) for r in session.execute(select(t).order_by(*t.primary_key.columns))]
            for t in Base.metadata.sorted_tables
        }

    return api.ctx.db.read(read)


def strip(doc: Any) -> Any:
    """Drop the fields an import may change (documented in service/exports.py)."""
    if isinstance(doc, dict):
        return {k: strip(v) for k, v in doc.items() if k not in ("id", "exported_at")}
    if isinstance(doc, list):
        return [strip(v) for v in doc]
    return doc


def without_trial_ids(doc: Any) -> Any:
    """A stripped document without its trial ids (remapped by an import into the same database)."""
    for w in doc["wafers"]:
        for robot in w["robots"]:
            robot.pop("best_trial_id")
            for t in robot["trials"]:
                t.pop("trial_id")
    return doc


def as_imported(original: dict[str, Any], again: dict[str, Any]) -> dict[str, Any]:
    """The export ``original`` as its import's export must read (service/exports.py): every event marked
    imported, then the import's own ``campaign_imported`` event (taken from ``again``, checked here);
    every active claim released at the import, its robot ready with the attempt given back."""
    own = again["events"][-1]
    assert own["kind"] == "campaign_imported" and own["actor"].startswith("staff:"), own
    assert own["data"]["source_campaign"] == original["campaign"]["name"]
    assert own["data"]["source_campaign_id"] == original["campaign"]["id"]
    assert own["data"]["exported_at"] == original["exported_at"].replace("Z", "+00:00")
    events = [e | {"data": e["data"] | {"imported": True}} for e in original["events"]]
    doc = copy.deepcopy(original) | {"events": [*events, own]}
    leases = []
    for cl in doc["claims"]:
        if cl["status"] == "active":
            cl |= {"status": "released", "ended_at": own["at"], "end_reason": IMPORT_END_REASON}
            leases.append([cl["wafer_index"], cl["slot"]])
            (robot,) = (
                r
                for w in doc["wafers"]
                if w["index"] == cl["wafer_index"]
                for r in w["robots"]
                if r["slot"] == cl["slot"]
            )
            robot |= {"status": "ready", "claimed_by": None, "attempts": robot["attempts"] - 1}
            robot["ready_at"] = own["at"]
    assert own["data"]["leases_ended"] == leases
    return doc


def physical_campaign(api: Api) -> int:
    """A campaign tested on a stand: a defective, a failed, a needs_attention and done robots, manual
    trials (one on a done robot), a cancelled wafer, a lapsed claim, and a claim still held."""
    c = api.post(
        "/api/v1/campaigns",
        small_campaign(auto_fabricate=False, wafer_capacity=5, wafer_budget=3, max_failures=1),
    ).json()
    wafers = f"/api/v1/campaigns/{c['id']}/wafers"
    w0 = api.get(wafers).json()["items"][0]
    assert api.post(f"/api/v1/wafers/{w0['id']}/order", {"po": "PO-4711"}).status_code == 200
    assert api.post(f"/api/v1/wafers/{w0['id']}/fabricated", {"defective_slots": [1]}).status_code == 200

    def claim() -> dict[str, Any]:
        r = api.post("/api/v1/claims", {"worker_name": "stand-1"}, role="worker")
        assert r.status_code == 201, r.text
        return r.json()

    def manual(robot_id: int, reward: float) -> None:
        body = {"controller": controller_for(c, 0.3), "reward": reward, "operator": "ana", "notes": "by hand"}
        assert api.post(f"/api/v1/robots/{robot_id}/trials", body).status_code == 201

    done = tune_robot(api, claim())
    g = claim()  # a failed evaluation: needs_attention (max_failures 1)
    api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, 0, 0.2, phase="init"), role="worker")
    body = {"epoch": g["epoch"], "reason": "driver exited", "evaluation_failed": True}
    assert api.post(f"/api/v1/claims/{g['claim_id']}/release", body, role="worker").status_code == 200
    g = claim()  # a lapsed lease, then tuned
    assert isinstance(api.clock, FakeClock)
    api.clock.advance(10)
    from service import claims

    assert claims.reap_expired(api.ctx) == 1
    tune_robot(api, claim())
    rest = [r for r in api.get(wafers).json()["items"][0]["robots"] if r["status"] == "ready"]
    manual(rest[0]["id"], 0.4)
    assert api.post(f"/api/v1/robots/{rest[0]['id']}/broken", {"reason": "leg snapped"}).status_code == 200
    manual(done["id"], 9.0)  # on a done robot: its best is recomputed
    assert api.plan() == 1
    w1 = api.get(wafers).json()["items"][1]
    assert api.post(f"/api/v1/wafers/{w1['id']}/cancel", {"reason": "fab line down"}).status_code == 200
    assert api.plan() == 1
    w2 = api.get(wafers).json()["items"][2]
    assert api.post(f"/api/v1/wafers/{w2['id']}/order").status_code == 200
    assert api.post(f"/api/v1/wafers/{w2['id']}/fabricated").status_code == 200
    g = claim()  # held at the export
    api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, 0, 0.7, phase="init"), role="worker")
    statuses = {r["status"] for w in api.get(wafers).json()["items"] for r in w["robots"]}
    assert statuses >= {"done", "defective", "failed", "needs_attention", "claimed", "ready"}, statuses
    return c["id"]
