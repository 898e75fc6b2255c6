"""The worker protocol: claims, leases, fencing, reaping, idempotent trial posts, ownership."""

from __future__ import annotations

import uuid

import pytest
from service_helpers import Api, controller_for, small_campaign, trial_body, tune_robot
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from service import claims as claim_cases
from service.models import Claim, ControllerTrial, Event, Robot


def _counts(api: Api) -> tuple[int, int, int]:
    def q(s):
        return (
            s.scalar(select(func.count()).select_from(ControllerTrial)),
            s.scalar(select(func.count()).select_from(Claim)),
            s.scalar(select(func.count()).where(Claim.status == "active")),
        )

    return api.ctx.db.read(q)


def _claim_of(api: Api, campaign_id: int) -> dict:
    r = api.post("/api/v1/claims", {"campaign_id": campaign_id}, role="worker")
    assert r.status_code == 201, r.text
    return r.json()


def _claim(api: Api, role: str = "worker") -> dict:
    r = api.post("/api/v1/claims", {"worker_name": role}, role=role)
    assert r.status_code == 201, r.text
    return r.json()


def test_claim_grants_lease_epoch_settings_and_nothing_twice(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    grants = [_claim(api) for _ in range(3)]
    assert len({g["robot"]["id"] for g in grants}) == 3
    g = grants[0]
    assert g["epoch"] == 1 and g["lease_s"] == 2.0 and g["heartbeat_s"] == pytest.approx(2 / 3)
    assert (
        g["robot"]["status"] == "claimed"
        and g["robot"]["attempts"] == 1
        and g["robot"]["claimed_by"] == "worker"
    )
    assert (
        g["campaign"]["contextual"] is True
        and len(g["campaign"]["controller_space"]) == 8
        and g["trials"] == []
    )
    assert api.post("/api/v1/claims", role="worker").status_code == 204  # no body at all is fine too
    wafer = api.get(f"/api/v1/wafers/{g['robot']['wafer_id']}").json()
    assert wafer["status"] == "testing"


def test_heartbeat_extends_lease_and_fencing_rejects_stale_epoch(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    api.clock.advance(1.5)
    r = api.post(f"/api/v1/claims/{g['claim_id']}/heartbeat", {"epoch": 1}, role="worker")
    assert r.status_code == 200 and r.json()["lease_expires_at"] > g["lease_expires_at"]
    before = _counts(api)
    for path, body in [
        ("heartbeat", {"epoch": 2}),
        ("trials", trial_body(g, 0, 1.0) | {"epoch": 2}),
        ("complete", {"epoch": 2}),
        ("release", {"epoch": 2}),
    ]:
        r = api.post(f"/api/v1/claims/{g['claim_id']}/{path}", body, role="worker")
        assert r.status_code == 409 and r.json()["code"] == "stale_epoch", (path, r.text)
    assert _counts(api) == before


def test_lease_expiry_reaping_and_needs_attention_after_max_attempts(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign(wafer_capacity=1, max_attempts=2))
    g1 = _claim(api)
    r = api.post(
        f"/api/v1/claims/{g1['claim_id']}/trials", trial_body(g1, 0, 1.0, phase="init"), role="worker"
    )
    assert r.status_code == 201
    api.clock.advance(2.01)
    # lapsed but not yet reaped: every write is refused, nothing changes
    before = _counts(api)
    r = api.post(f"/api/v1/claims/{g1['claim_id']}/heartbeat", {"epoch": 1}, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "lease_expired"
    r = api.post(f"/api/v1/claims/{g1['claim_id']}/trials", trial_body(g1, 1, 1.0), role="worker")
    assert r.status_code == 409 and r.json()["code"] == "lease_expired"
    assert _counts(api) == before
    assert claim_cases.reap_expired(api.ctx) == 1
    assert claim_cases.reap_expired(api.ctx) == 0  # each claim is reaped once
    robot = api.get(f"/api/v1/robots/{g1['robot']['id']}").json()
    assert robot["status"] == "ready" and robot["attempts"] == 1
    # the next claim resumes from the posted trial, with a new epoch; the old claim stays dead
    g2 = _claim(api, "worker_b")
    assert g2["robot"]["id"] == g1["robot"]["id"] and g2["epoch"] == 2
    assert [t["index"] for t in g2["trials"]] == [0] and g2["robot"]["attempts"] == 2
    r = api.post(f"/api/v1/claims/{g1['claim_id']}/heartbeat", {"epoch": 1}, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "claim_not_active"
    api.clock.advance(2.5)
    assert claim_cases.reap_expired(api.ctx) == 1
    robot = api.get(f"/api/v1/robots/{g1['robot']['id']}").json()
    assert robot["status"] == "needs_attention" and robot["attempts"] == 2
    # its wafer (K=1) is now complete; the planner proposes the next (the robot is never re-offered)
    assert api.plan() == 1
    assert _claim(api)["robot"]["id"] != g1["robot"]["id"]
    c = api.get(f"/api/v1/campaigns/{g1['campaign']['id']}/wafers").json()["items"]
    assert [w["status"] for w in c] == ["complete", "testing"]


def _events(api: Api, kind: str) -> list[Event]:
    return api.ctx.db.read(
        lambda s: list(s.scalars(select(Event).where(Event.kind == kind).order_by(Event.id)))
    )


def test_a_poisoned_claim_is_quarantined_and_the_reaper_reaps_every_other_lease(api: Api) -> None:
    """An active, lapsed claim on a robot that is not ``claimed`` (as an import can leave one) cannot be
    reaped; it must neither stop the pass nor come back at the head of every pass."""
    imported = api.post("/api/v1/campaigns", small_campaign(name="imported")).json()
    victim = api.post("/api/v1/campaigns", small_campaign(name="victim")).json()
    poisoned = _claim_of(api, imported["id"])
    robot_id = poisoned["robot"]["id"]

    def poison(s):  # the robot is ready while its claim is still active
        s.get(Robot, robot_id).status = "ready"

    api.ctx.db.write(poison)
    api.clock.advance(0.5)
    first = _claim_of(api, victim["id"])  # lapses after the poisoned claim: reaped after it
    api.clock.advance(2.01)
    reaper = api.app.state.reaper
    assert reaper.run_once() == 1
    assert (reaper.failed, reaper.quarantined) == (1, 1)
    assert api.get(f"/api/v1/robots/{first['robot']['id']}").json()["status"] == "ready"
    claim = api.ctx.db.read(lambda s: s.get(Claim, poisoned["claim_id"]))
    assert claim.status == "expired" and claim.end_reason.startswith("quarantined: ")
    reason = f"robot {robot_id} is ready; it cannot become ready"
    assert reason in claim.end_reason
    [event] = _events(api, "claim_quarantined")
    assert (event.robot_id, event.campaign_id, event.actor) == (robot_id, imported["id"], "system")
    assert event.data["claim_id"] == poisoned["claim_id"] and event.data["robot_status"] == "ready"
    assert reason in event.data["reason"]
    assert all(e.robot_id != robot_id for e in _events(api, "claim_expired"))
    # the next passes: the quarantined claim is not tried again, other lapsed leases are still reaped
    second = _claim_of(api, victim["id"])
    api.clock.advance(2.01)
    assert reaper.run_once() == 1
    assert (reaper.failed, reaper.quarantined) == (1, 1)
    assert api.get(f"/api/v1/robots/{second['robot']['id']}").json()["status"] == "ready"
    assert reaper.run_once() == 0 and reaper.failed == 1
    assert len(_events(api, "claim_quarantined")) == 1
    # the poisoned robot is left as it was, and can be claimed again (its stale claim no longer blocks it)
    again = _claim_of(api, imported["id"])
    assert again["robot"]["id"] == robot_id and again["epoch"] == poisoned["epoch"] + 1


def test_a_database_failure_quarantines_nothing(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    """A reap that fails because the database did (not the claim) leaves the claim for the next pass."""
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    api.clock.advance(2.01)

    def down(ctx, session, *, claim_id):
        raise OperationalError("UPDATE claim", {}, Exception("server closed the connection"))

    monkeypatch.setattr(claim_cases, "_reap_one", down)
    assert claim_cases.reap_pass(api.ctx) == (0, 1, 0)
    monkeypatch.undo()
    assert api.ctx.db.read(lambda s: s.get(Claim, g["claim_id"]).status) == "active"
    assert claim_cases.reap_pass(api.ctx) == (1, 0, 0)
    assert api.get(f"/api/v1/robots/{g['robot']['id']}").json()["status"] == "ready"
    assert not _events(api, "claim_quarantined")


def test_heartbeat_keeps_a_slow_worker_alive(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    for _ in range(10):  # 10 leases long, heartbeating every L/3
        api.clock.advance(0.66)
        assert (
            api.post(f"/api/v1/claims/{g['claim_id']}/heartbeat", {"epoch": 1}, role="worker").status_code
            == 200
        )
        assert claim_cases.reap_expired(api.ctx) == 0
    tune_robot(api, g)


def test_trial_post_is_idempotent(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    body = trial_body(g, 0, 1.25, phase="init")
    r1 = api.post(f"/api/v1/claims/{g['claim_id']}/trials", body, role="worker")
    r2 = api.post(f"/api/v1/claims/{g['claim_id']}/trials", body, role="worker")
    assert (r1.status_code, r2.status_code) == (201, 200)
    assert r1.json() == r2.json()
    assert r1.json()["morphology"] == g["robot"]["morphology"]
    before = _counts(api)
    r = api.post(f"/api/v1/claims/{g['claim_id']}/trials", body | {"reward": 1.3}, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "idempotency_conflict"
    r = api.post(
        f"/api/v1/claims/{g['claim_id']}/trials", body | {"trial_id": str(uuid.uuid4())}, role="worker"
    )
    assert r.status_code == 409 and r.json()["code"] == "trial_index_taken"
    assert _counts(api) == before
    # after completion, a retry of an acknowledged post still returns the stored row
    tune_robot(api, g, start=1)
    r3 = api.post(f"/api/v1/claims/{g['claim_id']}/trials", body, role="worker")
    assert r3.status_code == 200 and r3.json()["id"] == r1.json()["id"]
    # but a new trial on the finished claim is refused
    r = api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, 9, 1.0), role="worker")
    assert r.status_code == 409 and r.json()["code"] == "claim_not_active"


def test_controller_is_checked_against_the_space(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    bad = controller_for(g["campaign"], 0.5)
    bad[0] = 100.0  # cpg_freq in [1, 45]
    for controller in (bad, bad[:7]):
        r = api.post(
            f"/api/v1/claims/{g['claim_id']}/trials",
            trial_body(g, 0, 1.0) | {"controller": controller},
            role="worker",
        )
        assert r.status_code == 422 and r.json()["code"] == "controller_out_of_space"
    assert _counts(api)[0] == 0


def test_best_reward_is_over_bo_trials_and_complete_needs_a_trial(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    r = api.post(f"/api/v1/claims/{g['claim_id']}/complete", {"epoch": 1}, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "no_trials"
    url = f"/api/v1/claims/{g['claim_id']}/trials"
    assert api.post(url, trial_body(g, 0, 9.0, phase="init"), role="worker").status_code == 201
    assert api.post(url, trial_body(g, 1, 2.0), role="worker").status_code == 201
    assert api.post(url, trial_body(g, 2, 3.0), role="worker").status_code == 201
    robot = api.post(f"/api/v1/claims/{g['claim_id']}/complete", {"epoch": 1}, role="worker").json()
    assert robot["status"] == "done" and robot["best_reward"] == 3.0 and robot["best_reward_any"] == 9.0
    assert robot["n_trials"] == 3
    trials = api.get(f"/api/v1/robots/{robot['id']}/trials").json()["items"]
    assert str(robot["best_trial_id"]) == trials[2]["trial_id"]
    r = api.post(f"/api/v1/claims/{g['claim_id']}/complete", {"epoch": 1}, role="worker")
    assert r.status_code == 200 and r.json() == robot  # a repeat (lost answer) gets the stored outcome


def test_release_gives_the_robot_back_or_fails_it(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    r = api.post(f"/api/v1/claims/{g['claim_id']}/release", {"epoch": 1, "reason": "shutdown"}, role="worker")
    assert r.status_code == 200 and r.json()["status"] == "ready" and r.json()["attempts"] == 0
    g2 = _claim(api)
    assert g2["robot"]["id"] == g["robot"]["id"] and g2["epoch"] == 2
    r = api.post(f"/api/v1/claims/{g2['claim_id']}/release", {"epoch": 2, "failed": True}, role="worker")
    assert r.status_code == 200 and r.json()["status"] == "failed"


def test_worker_cannot_touch_another_workers_claim_and_staff_cannot_post(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api, "worker")
    before = _counts(api)
    for path, body in [
        ("heartbeat", {"epoch": 1}),
        ("trials", trial_body(g, 0, 1.0)),
        ("complete", {"epoch": 1}),
    ]:
        r = api.post(f"/api/v1/claims/{g['claim_id']}/{path}", body, role="worker_b")
        assert r.status_code == 403 and r.json()["code"] == "not_claim_owner"
        r = api.post(f"/api/v1/claims/{g['claim_id']}/{path}", body, role="staff")
        assert r.status_code == 403 and r.json()["code"] == "forbidden"
    assert api.post("/api/v1/claims", {}, role="staff").status_code == 403
    assert api.post("/api/v1/campaigns", small_campaign(), role="worker").status_code == 403
    assert api.post(f"/api/v1/wafers/{g['robot']['wafer_id']}/cancel", {}, role="worker").status_code == 403
    assert _counts(api) == before
    assert api.client.get("/api/v1/campaigns").status_code == 401
    assert api.client.get("/api/v1/campaigns", params={"token": api.tokens["staff"]}).status_code == 401
    assert api.client.get("/health").status_code == 200


def test_worker_trial_index_is_bounded_by_the_budget(api: Api) -> None:
    """A worker's index at or past ``trials_per_robot`` is a 409 that stores nothing (issue 14 item 6)."""
    api.post("/api/v1/campaigns", small_campaign())  # trials_per_robot = 4
    g = _claim(api)
    before = _counts(api)
    for index in (4, 5, 2**31 - 1):
        r = api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, index, 1.0), role="worker")
        assert r.status_code == 409, r.text
        assert r.json()["code"] == "trial_index_out_of_budget"
        assert r.json()["detail"] == {"index": index, "trials_per_robot": 4}
        assert "indices 0 to 3" in r.json()["message"]
    assert _counts(api) == before
    r = api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, 3, 1.0), role="worker")
    assert r.status_code == 201, r.text  # the last index of the budget is fine, in any order


def test_an_admin_acts_on_a_workers_claim_only_explicitly_and_audited(api: Api) -> None:
    """Issue 14 item 8 (L2): without X-Fabloop-Override an admin is refused; with it, every write is an
    ``admin_override`` event and the trial is stored under the admin, not the worker."""
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    url = f"/api/v1/claims/{g['claim_id']}"
    before = _counts(api)
    r = api.post(f"{url}/trials", trial_body(g, 0, 1.0), role="admin")
    assert r.status_code == 403 and r.json()["code"] == "override_required", r.text
    assert "X-Fabloop-Override" in r.json()["message"] and _counts(api) == before
    override = {**api.h("admin"), "X-Fabloop-Override": "stand 2 rerun after a driver crash"}
    r = api.client.post(f"{url}/trials", json=trial_body(g, 0, 1.0), headers=override)
    assert r.status_code == 201, r.text
    assert r.json()["worker"] == "admin:admin"  # stored under the admin, not the worker
    r = api.client.post(f"{url}/heartbeat", json={"epoch": g["epoch"]}, headers=override)
    assert r.status_code == 200

    def events(s):
        rows = s.scalars(select(Event).where(Event.kind == "admin_override").order_by(Event.id)).all()
        return [(e.actor, e.data["action"], e.data["reason"], e.data["worker"]) for e in rows]

    assert api.ctx.db.read(events) == [
        ("admin:admin", "trial", "stand 2 rerun after a driver crash", "worker"),
        ("admin:admin", "heartbeat", "stand 2 rerun after a driver crash", "worker"),
    ]
    # the worker's own writes are not overrides
    assert api.post(f"{url}/trials", trial_body(g, 1, 1.0), role="worker").status_code == 201
    assert len(api.ctx.db.read(events)) == 2


def test_a_token_holds_at_most_its_cap_of_active_claims(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 14 item 5: the cap is stated in every grant; one more claim is a 429 with Retry-After."""
    monkeypatch.setattr(api.ctx.settings, "max_active_claims", 2)
    api.post("/api/v1/campaigns", small_campaign(wafer_capacity=5))
    grants = [_claim(api), _claim(api)]
    assert all(g["max_active_claims"] == 2 for g in grants)
    before = _counts(api)
    r = api.post("/api/v1/claims", {"worker_name": "worker"}, role="worker")
    assert r.status_code == 429 and r.json()["code"] == "claim_cap_reached", r.text
    assert r.headers["retry-after"] == "5"
    assert r.json()["detail"] == {"active_claims": 2, "max_active_claims": 2}
    assert _counts(api) == before  # nothing claimed
    assert _claim(api, "worker_b")["robot"]["id"] not in {g["robot"]["id"] for g in grants}  # per token
    tune_robot(api, grants[0])
    assert _claim(api)["max_active_claims"] == 2  # one finished: room for the next


def test_a_worker_name_belongs_to_its_token(api: Api) -> None:
    """Issue 14 item 8: one machine cannot claim under another's name; a revoked token frees the name."""
    api.post("/api/v1/campaigns", small_campaign())
    assert api.post("/api/v1/claims", {"worker_name": "rig-1"}, role="worker").status_code == 201
    before = _counts(api)
    r = api.post("/api/v1/claims", {"worker_name": "rig-1"}, role="worker_b")
    assert r.status_code == 403 and r.json()["code"] == "worker_name_taken", r.text
    assert "rig-1" in r.json()["message"] and _counts(api) == before  # no robot claimed
    assert api.post("/api/v1/claims", {"worker_name": "rig-1"}, role="worker").status_code == 201  # its own
    made = api.post("/api/v1/tokens", {"role": "worker", "name": "rig-1 again"}, role="admin").json()
    r = api.client.post(
        "/api/v1/claims", json={"worker_name": "rig-1"}, headers={"Authorization": f"Bearer {made['token']}"}
    )
    assert r.status_code == 403  # still bound to the live token
    tokens = api.get("/api/v1/tokens", role="admin").json()
    first = next(t for t in tokens if t["role"] == "worker" and t["name"] == "worker")
    assert api.post(f"/api/v1/tokens/{first['id']}/revoke", role="admin").status_code == 200
    r = api.client.post(
        "/api/v1/claims", json={"worker_name": "rig-1"}, headers={"Authorization": f"Bearer {made['token']}"}
    )
    assert r.status_code == 201, r.text  # the machine's new token takes the name over


def test_a_repeated_claim_request_gets_the_same_grant(api: Api) -> None:
    """The worker lost the answer to POST /claims and repeats it: same claim, no second robot claimed."""
    api.post("/api/v1/campaigns", small_campaign())
    body = {"worker_name": "w", "request_id": str(uuid.uuid4())}
    first = api.post("/api/v1/claims", body, role="worker")
    assert first.status_code == 201, first.text
    before = _counts(api)
    again = api.post("/api/v1/claims", body, role="worker")
    assert again.status_code == 201, again.text
    assert again.json() == first.json()
    assert _counts(api) == before  # no second claim, no robot stranded
    robot = api.get(f"/api/v1/robots/{first.json()['robot']['id']}").json()
    assert robot["attempts"] == 1 and robot["status"] == "claimed"
    # another token's request with the same id is its own request
    other = api.post("/api/v1/claims", body | {"worker_name": "w-b"}, role="worker_b")
    assert other.status_code == 201 and other.json()["robot"]["id"] != robot["id"]
    # once the claim has ended, the repeat says so and claims nothing
    tune_robot(api, first.json())
    before = _counts(api)
    r = api.post("/api/v1/claims", body, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "claim_request_ended"
    assert r.json()["detail"] == {"claim_id": first.json()["claim_id"], "status": "completed"}
    assert _counts(api) == before
    # a lapsed lease too (before the reaper ran), then with a new id the worker claims again
    body = {"worker_name": "w", "request_id": str(uuid.uuid4())}
    g = api.post("/api/v1/claims", body, role="worker").json()
    api.clock.advance(2.5)
    r = api.post("/api/v1/claims", body, role="worker")
    assert r.status_code == 409 and r.json()["detail"] == {"claim_id": g["claim_id"], "status": "lapsed"}
    assert claim_cases.reap_expired(api.ctx) == 2  # this claim and worker_b's
    assert api.get(f"/api/v1/robots/{g['robot']['id']}").json()["status"] == "ready"
    fresh = api.post("/api/v1/claims", body | {"request_id": str(uuid.uuid4())}, role="worker")
    assert fresh.status_code == 201 and fresh.json()["claim_id"] != g["claim_id"]


def test_repeated_complete_and_release_answer_the_stored_outcome(api: Api) -> None:
    """A lost answer to /complete or /release: the repeat is a 200 with the robot, changing nothing."""
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    done = tune_robot(api, g)
    url = f"/api/v1/claims/{g['claim_id']}"
    before = api.ctx.db.read(lambda s: s.scalar(select(func.count()).select_from(Event)))
    r = api.post(f"{url}/complete", {"epoch": g["epoch"]}, role="worker")
    assert r.status_code == 200 and r.json() == done and done["status"] == "done"
    assert api.ctx.db.read(lambda s: s.scalar(select(func.count()).select_from(Event))) == before
    assert (
        api.post(f"{url}/complete", {"epoch": g["epoch"] + 1}, role="worker").json()["code"]
        == "claim_not_active"
    )
    assert (
        api.post(f"{url}/release", {"epoch": g["epoch"]}, role="worker").json()["code"] == "claim_not_active"
    )
    assert api.post(f"{url}/complete", {"epoch": g["epoch"]}, role="worker_b").status_code == 403
    # release, then its repeat
    g = _claim(api)
    url = f"/api/v1/claims/{g['claim_id']}"
    r1 = api.post(f"{url}/release", {"epoch": g["epoch"], "reason": "stand busy"}, role="worker")
    r2 = api.post(f"{url}/release", {"epoch": g["epoch"], "reason": "stand busy"}, role="worker")
    assert (r1.status_code, r2.status_code) == (200, 200) and r2.json() == r1.json()
    assert r1.json()["status"] == "ready"
    assert (
        api.post(f"{url}/complete", {"epoch": g["epoch"]}, role="worker").json()["code"] == "claim_not_active"
    )


def test_manual_real_stand_trial(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)
    body = {
        "controller": controller_for(g["campaign"], 0.2),
        "reward": 0.4,
        "operator": "A. Liao",
        "station": "s2",
    }
    r = api.post(f"/api/v1/robots/{g['robot']['id']}/trials", body)
    assert r.status_code == 409 and r.json()["code"] == "robot_not_testable"  # claimed by a worker
    robot = tune_robot(api, g)
    r = api.post(f"/api/v1/robots/{robot['id']}/trials", body | {"reward": 99.0})
    assert r.status_code == 201, r.text
    t = r.json()
    assert t["provenance"]["kind"] == "real" and t["provenance"]["operator"] == "A. Liao" and t["index"] == 4
    robot = api.get(f"/api/v1/robots/{robot['id']}").json()
    assert robot["best_reward"] == 99.0 and robot["n_trials"] == 5
    assert api.post(f"/api/v1/robots/{robot['id']}/trials", body, role="worker").status_code == 403


def test_campaign_trials_cursor(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign(trials_per_robot=5)).json()
    g = _claim(api)
    for i in range(5):
        r = api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, i, float(i)), role="worker")
        assert r.status_code == 201, r.text
    page = api.get(f"/api/v1/campaigns/{c['id']}/trials?limit=3", role="worker").json()
    assert [t["index"] for t in page["items"]] == [0, 1, 2]
    page2 = api.get(f"/api/v1/campaigns/{c['id']}/trials?after={page['next_cursor']}", role="worker").json()
    assert [t["index"] for t in page2["items"]] == [3, 4]
    page3 = api.get(f"/api/v1/campaigns/{c['id']}/trials?after={page2['next_cursor']}", role="worker").json()
    assert page3["items"] == [] and page3["next_cursor"] == page2["next_cursor"]
    assert page["items"][0]["morphology"] == g["robot"]["morphology"]


def test_robot_trials_come_in_pages_of_a_stated_size(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign(trials_per_robot=5))
    g = _claim(api)
    for i in range(5):
        r = api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, i, float(i)), role="worker")
        assert r.status_code == 201, r.text
    url = f"/api/v1/robots/{g['robot']['id']}/trials"
    pages, start = [], 0
    while start is not None:
        page = api.get(f"{url}?limit=2&start={start}").json()
        pages.append([t["index"] for t in page["items"]])
        start = page["next_cursor"]
    assert pages == [[0, 1], [2, 3], [4]]
    whole = api.get(url).json()  # the default page (PAGE_MAX = 1000) holds them all
    assert [t["index"] for t in whole["items"]] == [0, 1, 2, 3, 4] and whole["next_cursor"] is None
    for bad in ("limit=0", "limit=1001", "start=-1"):
        r = api.get(f"{url}?{bad}")
        assert r.status_code == 422, (bad, r.text)


def test_db_invariant_one_active_claim_per_robot(api: Api) -> None:
    """The partial unique index refuses a second active claim even if code tried to write one."""
    from datetime import timedelta

    from sqlalchemy.exc import IntegrityError

    api.post("/api/v1/campaigns", small_campaign())
    g = _claim(api)

    def write(s):
        now = api.clock.now()
        s.add(
            Claim(
                robot_id=g["robot"]["id"],
                campaign_id=g["campaign"]["id"],
                worker="x",
                epoch=99,
                attempt=1,
                status="active",
                claimed_at=now,
                lease_expires_at=now + timedelta(seconds=5),
                end_reason="",
            )
        )
        s.flush()

    with pytest.raises(IntegrityError):
        api.ctx.db.write(write)

    def bad_reward(s):
        s.execute(
            ControllerTrial.__table__.insert().values(
                trial_id=uuid.uuid4(),
                robot_id=g["robot"]["id"],
                campaign_id=g["campaign"]["id"],
                index=0,
                controller=[],
                reward=float("inf"),
                phase="bo",
                provenance_kind="sim",
                provenance={},
                metrics={},
                wall_s=0.0,
                notes="",
                created_at=api.clock.now(),
            )
        )

    with pytest.raises(IntegrityError):
        api.ctx.db.write(bad_reward)
    assert api.ctx.db.read(lambda s: s.get(Robot, g["robot"]["id"]).status) == "claimed"
