"""Imports are checked as a whole before anything is written (service/import_validation.py): each
document the security review got accepted (docs of 2026-12-16, L1 and H1) is refused 422
``import_invalid`` with the lab's names and no row written, counts and bests are recomputed, an active
lease is ended, imported events are marked, and every campaign of every released revision's upgrade
fixture still re-imports."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import upgrade_fixtures as uf
from fastapi.testclient import TestClient
from import_documents import every_row, physical_campaign
from service_helpers import Api, add_tokens, make_settings
from sqlalchemy import select

from service import claims
from service.clock import FakeClock
from service.main import create_app
from service.migrate import upgrade
from service.models import Claim, Event, Robot

Doc = dict[str, Any]


#: Stands for the JSON number ``1e309`` (which Python cannot write) in a mutated document.
BIG = "__1e309__"


def _post(api: Api, doc: Doc) -> Any:
    """POST a document as JSON the way a file would hold it (:data:`BIG` as ``1e309``)."""
    headers = api.h("staff") | {"Content-Type": "application/json"}
    text = json.dumps(doc).replace(f'"{BIG}"', "1e309")
    return api.client.post("/api/v1/campaigns/import", content=text, headers=headers)


def _robot(doc: Doc, status: str) -> tuple[int, int, Doc]:
    """``(wafer index, slot, robot)`` of the first robot of the document in ``status``."""
    for w in doc["wafers"]:
        for r in w["robots"]:
            if r["status"] == status:
                return w["index"], r["slot"], r
    raise AssertionError(f"no {status} robot")


def _wafer(doc: Doc, status: str) -> Doc:
    return next(w for w in doc["wafers"] if w["status"] == status)


# Each mutation edits a copy of the physical campaign's export and returns the words the refusal must
# hold (the lab's names of what is wrong).
Mutation = Callable[[Doc], str]


def _claimed_without_claim(doc: Doc) -> str:
    w, s, r = _robot(doc, "ready")
    r |= {"status": "claimed", "claimed_by": "ghost"}
    return f"wafer {w} slot {s}: the robot is claimed, but has no active claim"


def _active_claim_of_ready_robot(doc: Doc) -> str:
    # the review's H1: a lapsed active claim on a ready robot poisoned every reaper pass
    w, s, r = _robot(doc, "ready")
    r["epoch"] += 1
    claim = {
        "id": None,
        "wafer_index": w,
        "slot": s,
        "worker": "ghost",
        "epoch": r["epoch"],
        "attempt": 1,
        "status": "active",
        "claimed_at": "1970-01-01T00:00:00Z",
        "lease_expires_at": "1970-01-01T00:00:01Z",
        "heartbeat_at": None,
        "ended_at": None,
        "end_reason": "",
    }
    doc["claims"].append(claim)
    return f"wafer {w} slot {s}: the robot is ready, but its claim of epoch {r['epoch']} is active"


def _forty_robots(doc: Doc) -> str:
    w = _wafer(doc, "complete")
    model = _robot(doc, "defective")[2]
    w["robots"] = [copy.deepcopy(model) | {"slot": i} for i in range(40)]
    return f"wafer {w['index']} slot 5: the campaign's wafers have 5 slots (0 to 4)"


def _capacity_two(doc: Doc) -> str:
    doc["campaign"]["wafer_capacity"] = 2
    return "wafer 0 slot 2: the campaign's wafers have 2 slots (0 to 1)"


def _morphology_out_of_bounds(doc: Doc) -> str:
    w, s, r = _robot(doc, "ready")
    r["morphology"][0] = 1e300
    return f"wafer {w} slot {s}: morphology: parameter 'leg_scale_front' is 1e+300"


def _controller_out_of_bounds(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["trials"][0]["controller"][0] = 1e6
    return f"wafer {w} slot {s} trial {r['trials'][0]['index']}: controller: parameter"


def _wall_s(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["trials"][0]["wall_s"] = 1e300
    return f"wafer {w} slot {s} trial {r['trials'][0]['index']}: wall_s"


def _attempts(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["attempts"] = 10_000
    return f"wafer {w} slot {s}: 10000 attempts, but the campaign allows 3"


def _failures(doc: Doc) -> str:
    w, s, r = _robot(doc, "needs_attention")
    r["failures"] = 2
    return f"wafer {w} slot {s}: 2 failures, but the campaign allows 1"


def _complete_campaign_with_ready_robots(doc: Doc) -> str:
    doc["campaign"] |= {"status": "complete", "completed_at": "2026-12-01T00:00:00Z"}
    return "the campaign is complete but wafer 2 is testing"


def _ready_robot_on_complete_wafer(doc: Doc) -> str:
    w = _wafer(doc, "complete")
    w["robots"][0]["status"] = "ready"
    return f"wafer {w['index']} slot {w['robots'][0]['slot']}: a robot cannot be ready on a complete wafer"


def _ready_robot_on_proposed_wafer(doc: Doc) -> str:
    w = _wafer(doc, "testing")
    w |= {"status": "proposed", "ordered_at": None, "fabricated_at": None}
    slot = min(r["slot"] for r in w["robots"])
    status = next(r["status"] for r in w["robots"] if r["slot"] == slot)
    return f"wafer 2 slot {slot}: a robot cannot be {status} on a proposed wafer"


def _testing_wafer_with_nothing_to_test(doc: Doc) -> str:
    w = _wafer(doc, "testing")
    doc["claims"] = [c for c in doc["claims"] if c["status"] != "active"]
    for r in w["robots"]:
        r |= {"status": "failed", "claimed_by": None}
        r["epoch"] = sum(1 for c in doc["claims"] if (c["wafer_index"], c["slot"]) == (2, r["slot"]))
        r["trials"] = [t for t in r["trials"] if (t["claim_epoch"] or 0) <= r["epoch"]]
    return "wafer 2 is testing but has no robot left to test (it would have completed)"


def _over_budget(doc: Doc) -> str:
    doc["campaign"]["wafer_budget"] = 1
    return "2 wafers are not cancelled; the campaign's wafer budget is 1"


def _two_open_wafers(doc: Doc) -> str:
    w = _wafer(doc, "cancelled")
    w |= {"status": "proposed", "cancelled_at": None}
    return "wafers 1 and 2 are all open"


def _wafer_index_gap(doc: Doc) -> str:
    _wafer(doc, "testing")["index"] = 5
    doc["claims"] = [c | {"wafer_index": 5} if c["wafer_index"] == 2 else c for c in doc["claims"]]
    return "the wafers are numbered [0, 1, 5]"


def _epoch_without_claims(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["epoch"] += 3
    return f"wafer {w} slot {s}: epoch {r['epoch']}, but its claims have epochs"


def _epoch_huge(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["epoch"] = 2**31 - 1
    return f"wafer {w} slot {s}: epoch {2**31 - 1}, but its claims have epochs"


def _claim_epoch_of_no_claim(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["trials"][0]["claim_epoch"] = r["epoch"] + 1
    return f"wafer {w} slot {s} trial {r['trials'][0]['index']}: claim_epoch {r['epoch'] + 1} names no claim"


def _worker_trial_past_budget(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    worker = next(t for t in r["trials"] if t["claim_epoch"])
    worker["index"] = 4
    r["trials"] = [t for t in r["trials"] if t is worker or t["index"] != 4]
    return f"wafer {w} slot {s} trial 4: a worker's trial index is below the campaign's trials_per_robot (4)"


def _manual_trial_index_huge(doc: Doc) -> str:
    w, s, r = _robot(doc, "failed")
    manual = next(t for t in r["trials"] if t["claim_epoch"] is None)
    manual["index"] = 2**31 - 1
    return f"wafer {w} slot {s} trial {2**31 - 1}: the index is past trials_per_robot (4)"


def _trial_index_repeats(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["trials"][1]["index"] = r["trials"][0]["index"]
    return f"wafer {w} slot {s} trial {r['trials'][0]['index']}: the index repeats"


def _done_without_trials(doc: Doc) -> str:
    w, s, r = _robot(doc, "defective")
    r["status"] = "done"
    return f"wafer {w} slot {s}: the robot is done but has no trial"


def _real_trial_on_sim_campaign(doc: Doc) -> str:
    doc["campaign"]["evaluators"] = ["sim"]
    w, r, t = next(
        (w, r, t)
        for w in doc["wafers"]
        for r in w["robots"]
        for t in r["trials"]
        if t["provenance"]["kind"] == "real"
    )
    return (
        f"wafer {w['index']} slot {r['slot']} trial {t['index']}: a real trial, but the campaign admits "
        "sim evaluators only"
    )


def _provenance_kind(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["trials"][0]["provenance"]["kind"] = "evil"
    return f"wafer {w} slot {s} trial {r['trials'][0]['index']}: provenance.kind"


def _overflow_in_event_data(doc: Doc) -> str:
    # 1e309 is valid JSON that parses to inf (SQLite stored it as the token Infinity)
    doc["events"][0]["data"]["x"] = [1.0, BIG]
    return f"event 'campaign_created' at {doc['events'][0]['at'].replace('Z', '+00:00')}: data holds a number"


def _overflow_in_provenance(doc: Doc) -> str:
    w, s, r = _robot(doc, "done")
    r["trials"][0]["provenance"]["config_hash"] = BIG
    return f"wafer {w} slot {s} trial {r['trials'][0]['index']}: provenance holds a number that is not finite"


def _nul_in_trial_notes(doc: Doc) -> str:
    w, s, r = _robot(doc, "failed")
    r["trials"][0]["notes"] = "a\x00b"
    return f"wafer {w} slot {s} trial 0: notes holds a control character"


def _escape_in_claim_worker(doc: Doc) -> str:
    c = doc["claims"][0]
    c["worker"] = "rig\x1b[31m"
    return f"claim of wafer {c['wafer_index']} slot {c['slot']} epoch {c['epoch']}: worker holds a control"


def _newline_in_actor(doc: Doc) -> str:
    doc["events"][0]["actor"] = "staff:a\nadmin:root"
    return "actor holds a control character"


def _naive_timestamp(doc: Doc) -> str:
    doc["wafers"][0]["proposed_at"] = "2026-12-01T09:00:00"
    return "wafer 0: proposed_at has no time zone"


def _event_kind(doc: Doc) -> str:
    doc["events"][0]["kind"] = "Robot Done!"
    return "not an event kind"


def _event_of_unknown_robot(doc: Doc) -> str:
    doc["events"][0]["robot_at"] = [0, 4_000 // 10]
    return "event of unknown robot [0, 400]"


REFUSED: list[Mutation] = [
    _claimed_without_claim,
    _active_claim_of_ready_robot,
    _forty_robots,
    _capacity_two,
    _morphology_out_of_bounds,
    _controller_out_of_bounds,
    _wall_s,
    _attempts,
    _failures,
    _complete_campaign_with_ready_robots,
    _ready_robot_on_complete_wafer,
    _ready_robot_on_proposed_wafer,
    _testing_wafer_with_nothing_to_test,
    _over_budget,
    _two_open_wafers,
    _wafer_index_gap,
    _epoch_without_claims,
    _epoch_huge,
    _claim_epoch_of_no_claim,
    _worker_trial_past_budget,
    _manual_trial_index_huge,
    _trial_index_repeats,
    _done_without_trials,
    _real_trial_on_sim_campaign,
    _provenance_kind,
    _overflow_in_event_data,
    _overflow_in_provenance,
    _nul_in_trial_notes,
    _escape_in_claim_worker,
    _newline_in_actor,
    _naive_timestamp,
    _event_kind,
    _event_of_unknown_robot,
]


def test_inconsistent_documents_are_refused_whole(api: Api) -> None:
    doc = api.get(f"/api/v1/campaigns/{physical_campaign(api)}/export").json()
    before = every_row(api)
    failures = []
    for mutate in REFUSED:
        bad = copy.deepcopy(doc)
        words = mutate(bad)
        r = _post(api, bad)
        body = r.json()
        if r.status_code != 422 or body.get("code") != "import_invalid" or words not in body["message"]:
            failures.append(f"{mutate.__name__}: {r.status_code} {r.text[:300]} (expected {words!r})")
    assert not failures, "\n".join(failures)
    assert every_row(api) == before  # nothing written, in any table
    assert _post(api, doc).status_code == 201  # the document itself imports


def test_counts_and_bests_are_recomputed(api: Api) -> None:
    doc = api.get(f"/api/v1/campaigns/{physical_campaign(api)}/export").json()
    truth = {(w["index"], r["slot"]): r for w in doc["wafers"] for r in w["robots"]}
    forged = copy.deepcopy(doc)
    for w in forged["wafers"]:
        for r in w["robots"]:
            r |= {"n_trials": 999_999, "best_reward": 5e11, "best_reward_any": -5e11}
            r["best_trial_id"] = "00000000-0000-4000-8000-000000000000"
    r = _post(api, forged)
    assert r.status_code == 201, r.text
    assert r.json()["best"]["reward"] == 9.0  # the manual trial on the done robot, not 5e11
    again = api.get(f"/api/v1/campaigns/{r.json()['id']}/export").json()
    for w in again["wafers"]:
        for robot in w["robots"]:
            real = truth[(w["index"], robot["slot"])]
            assert robot["n_trials"] == len(real["trials"]) == real["n_trials"]
            assert robot["best_reward_any"] == real["best_reward_any"]
            assert robot["best_reward"] == real["best_reward"]
            assert (robot["best_trial_id"] is None) == (real["best_trial_id"] is None)
            if robot["status"] != "done":
                assert robot["best_reward"] is None


def test_an_imported_lease_is_ended_and_the_reaper_is_not_poisoned(api: Api) -> None:
    doc = api.get(f"/api/v1/campaigns/{physical_campaign(api)}/export").json()
    (held,) = [c for c in doc["claims"] if c["status"] == "active"]
    new = _post(api, doc).json()["id"]

    def rows(session: Any) -> tuple[list[Any], list[Any]]:
        active = session.scalars(select(Claim).where(Claim.campaign_id == new, Claim.status == "active"))
        claimed = session.scalars(select(Robot).where(Robot.campaign_id == new, Robot.status == "claimed"))
        return list(active), list(claimed)

    assert api.ctx.db.read(rows) == ([], [])
    copy_of_held = next(
        c
        for c in api.get(f"/api/v1/campaigns/{new}/export").json()["claims"]
        if c["epoch"] == held["epoch"]
        and (c["wafer_index"], c["slot"]) == (held["wafer_index"], held["slot"])
    )
    assert copy_of_held["status"] == "released" and copy_of_held["end_reason"].startswith("imported:")
    # the source's own lease still lapses and is reaped as usual
    assert isinstance(api.clock, FakeClock)
    api.clock.advance(60)
    assert claims.reap_expired(api.ctx) == 1


def test_imported_events_are_marked_and_the_import_is_recorded(api: Api) -> None:
    doc = api.get(f"/api/v1/campaigns/{physical_campaign(api)}/export").json()
    forged = {
        "id": None,
        "at": "2000-01-01T00:00:00Z",
        "kind": "token_created",
        "wafer_index": None,
        "robot_at": None,
        "actor": "admin:lab-admin",
        "data": {"imported": False},
    }
    doc["events"].append(forged)
    new = _post(api, doc).json()["id"]

    def events(session: Any) -> list[Event]:
        return list(session.scalars(select(Event).where(Event.campaign_id == new).order_by(Event.id)))

    rows = api.ctx.db.read(events)
    *copied, own = rows
    assert len(copied) == len(doc["events"])
    assert all(e.data["imported"] is True for e in copied)  # the forged one's "false" included
    assert (copied[-1].kind, copied[-1].actor) == ("token_created", "admin:lab-admin")
    assert own.kind == "campaign_imported" and own.actor.startswith("staff:")
    assert "imported" not in own.data
    assert own.data["source_campaign"] == doc["campaign"]["name"]
    assert own.data["source_campaign_id"] == doc["campaign"]["id"]
    assert own.data["leases_ended"] == [
        [c["wafer_index"], c["slot"]] for c in doc["claims"] if c["status"] == "active"
    ]
    # a re-import of the copy keeps the mark (and marks the copy's own import event)
    again = api.get(f"/api/v1/campaigns/{new}/export").json()
    third = _post(api, again).json()["id"]
    marks = [
        e.data.get("imported")
        for e in api.ctx.db.read(lambda s: list(s.scalars(select(Event).where(Event.campaign_id == third))))
    ]
    assert marks == [True] * (len(marks) - 1) + [None]


@pytest.mark.parametrize("revision", [r for r in uf.revisions() if uf.fixture_path(r).exists()])
def test_every_campaign_of_the_upgrade_fixtures_reimports(revision: str, tmp_path: Path) -> None:
    """The lab's data of every released revision, upgraded to head, exports and re-imports whole (on
    SQLite: the checks run on the document, before any write)."""
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    uf.restore(uf.load_fixture(revision), url)
    upgrade(url)
    app = create_app(make_settings(url), clock=FakeClock())
    with TestClient(app) as client:
        h = {"Authorization": f"Bearer {add_tokens(app)['staff']}"}
        campaigns = client.get("/api/v1/campaigns", headers=h).json()["items"]
        assert len(campaigns) >= 5
        for c in campaigns:
            doc = client.get(f"/api/v1/campaigns/{c['id']}/export", headers=h).json()
            r = client.post("/api/v1/campaigns/import", json=doc, headers=h)
            assert r.status_code == 201, (c["name"], r.text)
