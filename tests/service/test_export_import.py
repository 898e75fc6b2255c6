"""Export a whole campaign, import it, export again: identical modulo ids and exported_at."""

from __future__ import annotations

import csv
import io
from datetime import datetime

from import_documents import as_imported, physical_campaign, strip, without_trial_ids
from service_helpers import Api, run_worker, small_campaign, trial_body

from service.clock import FakeClock


def _finished_campaign(api: Api) -> int:
    c = api.post("/api/v1/campaigns", small_campaign(auto_fabricate=False, wafer_budget=2)).json()
    w0 = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    api.post(f"/api/v1/wafers/{w0['id']}/order", {"notes": "PO 7"})
    api.post(f"/api/v1/wafers/{w0['id']}/fabricated", {"defective_slots": [2]})
    # one lapsed claim in the history
    g = api.post("/api/v1/claims", {}, role="worker").json()
    api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, 0, 0.5, phase="init"), role="worker")
    assert isinstance(api.clock, FakeClock)
    api.clock.advance(10)
    from service import claims

    assert claims.reap_expired(api.ctx) == 1
    run_worker(api)
    w1 = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][1]
    api.post(f"/api/v1/wafers/{w1['id']}/order")
    api.post(f"/api/v1/wafers/{w1['id']}/fabricated")
    run_worker(api)
    assert api.get(f"/api/v1/campaigns/{c['id']}").json()["status"] == "complete"
    return c["id"]


def test_export_import_round_trip(api: Api) -> None:
    cid = _finished_campaign(api)
    r = api.get(f"/api/v1/campaigns/{cid}/export")
    assert r.status_code == 200
    original = r.json()
    assert original["format"] == "fabloop-campaign" and original["version"] == 1
    assert original["campaign"]["seed"] == 7 and original["code_version"]
    assert len(original["wafers"]) == 2 and len(original["claims"]) == 6 and original["events"]
    r = api.post("/api/v1/campaigns/import", original)
    assert r.status_code == 201, r.text
    imported = r.json()
    assert imported["id"] != cid and imported["status"] == "complete"
    assert imported["best"]["reward"] == api.get(f"/api/v1/campaigns/{cid}").json()["best"]["reward"]
    again = api.get(f"/api/v1/campaigns/{imported['id']}/export").json()
    # same database: the trial ids clashed and were remapped; everything else is identical
    a, b = strip(as_imported(original, again)), strip(again)
    ids_a = [t["trial_id"] for w in a["wafers"] for r in w["robots"] for t in r["trials"]]
    ids_b = [t["trial_id"] for w in b["wafers"] for r in w["robots"] for t in r["trials"]]
    assert len(ids_a) == len(ids_b) and not set(ids_a) & set(ids_b)
    assert without_trial_ids(a) == without_trial_ids(b)


def test_physical_campaign_round_trip(api: Api) -> None:
    cid = physical_campaign(api)
    original = api.get(f"/api/v1/campaigns/{cid}/export").json()
    r = api.post("/api/v1/campaigns/import", original)
    assert r.status_code == 201, r.text
    imported = r.json()
    assert imported["status"] == "active"
    assert imported["best"]["reward"] == api.get(f"/api/v1/campaigns/{cid}").json()["best"]["reward"] == 9.0
    again = api.get(f"/api/v1/campaigns/{imported['id']}/export").json()
    a, b = strip(as_imported(original, again)), strip(again)
    assert without_trial_ids(a) == without_trial_ids(b)
    # the copy's robot whose lease was ended is ready: a worker claims it and goes on from its trial
    wafer2 = api.get(f"/api/v1/campaigns/{imported['id']}/wafers").json()["items"][2]
    g = api.post("/api/v1/claims", {"worker_name": "stand-2", "campaign_id": imported["id"]}, role="worker_b")
    assert g.status_code == 201, g.text
    assert g.json()["robot"]["wafer_id"] == wafer2["id"]


def test_the_streamed_export_is_the_document_byte_for_byte(api: Api, monkeypatch) -> None:
    from service import exports

    cid = physical_campaign(api)
    for page in (exports.EXPORT_PAGE_ROWS, 2):  # 2: the claims and the events come in several pages
        monkeypatch.setattr(exports, "EXPORT_PAGE_ROWS", page)
        r = api.get(f"/api/v1/campaigns/{cid}/export")
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        assert "content-length" not in r.headers  # streamed
        at = datetime.fromisoformat(r.json()["exported_at"])
        built = api.ctx.db.read(lambda s, at=at: exports.build_export(s, cid, now=at).model_dump_json())
        assert r.content == built.encode()
        assert len(r.json()["claims"]) > 2 and len(r.json()["events"]) > 2
    r = api.get("/api/v1/campaigns/999999/export")
    assert r.status_code == 404 and r.json()["code"] == "campaign_not_found", r.text


def test_import_into_another_database_keeps_trial_ids(api: Api, tmp_path) -> None:
    from fastapi.testclient import TestClient
    from service_helpers import add_tokens, make_settings

    from service.main import create_app
    from service.migrate import upgrade

    cid = _finished_campaign(api)
    original = api.get(f"/api/v1/campaigns/{cid}/export").json()
    url = f"sqlite:///{tmp_path / 'other.db'}"
    upgrade(url)
    other = create_app(make_settings(url))
    with TestClient(other) as client:
        h = {"Authorization": f"Bearer {add_tokens(other)['staff']}"}
        new = client.post("/api/v1/campaigns/import", json=original, headers=h).json()
        again = client.get(f"/api/v1/campaigns/{new['id']}/export", headers=h).json()
    assert strip(as_imported(original, again)) == strip(again)


def test_import_rejects_bad_documents_and_writes_nothing(api: Api) -> None:
    cid = _finished_campaign(api)
    doc = api.get(f"/api/v1/campaigns/{cid}/export").json()
    n = len(api.get("/api/v1/campaigns").json()["items"])
    bad_version = doc | {"version": 2}
    assert api.post("/api/v1/campaigns/import", bad_version).status_code == 422
    dup = doc | {"wafers": [doc["wafers"][0], doc["wafers"][0]]}
    r = api.post("/api/v1/campaigns/import", dup)
    assert r.status_code == 422 and r.json()["code"] == "import_invalid"
    assert api.post("/api/v1/campaigns/import", doc, role="worker").status_code == 403
    # Integers beyond the database's INTEGER: the same 422 on SQLite (which could store them) and PostgreSQL.
    big = 2**31
    robot0 = doc["wafers"][0]["robots"][0]
    overflows = [
        doc | {"campaign": doc["campaign"] | {"trials_per_robot": big}},
        doc | {"wafers": [doc["wafers"][0] | {"robots": [robot0 | {"n_trials": big}]}, *doc["wafers"][1:]]},
        doc | {"claims": [doc["claims"][0] | {"epoch": big}, *doc["claims"][1:]]},
    ]
    for bad in overflows:
        r = api.post("/api/v1/campaigns/import", bad)
        assert r.status_code == 422, r.text
    assert len(api.get("/api/v1/campaigns").json()["items"]) == n


def test_csv_levels(api: Api) -> None:
    cid = _finished_campaign(api)
    for level, rows_expected in (("wafers", 2), ("robots", 6), ("trials", 20), ("claims", 6)):
        r = api.get(f"/api/v1/campaigns/{cid}/export?format=csv&level={level}")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        rows = list(csv.DictReader(io.StringIO(r.text)))
        assert len(rows) == rows_expected, level
    trials = list(
        csv.DictReader(io.StringIO(api.get(f"/api/v1/campaigns/{cid}/export?format=csv&level=trials").text))
    )
    assert {"m_leg_scale_front", "c_cpg_freq", "reward", "phase"} <= set(trials[0])
    assert api.get(f"/api/v1/campaigns/{cid}/export?format=csv&level=nope").status_code == 422


def test_the_streamed_csv_is_the_in_memory_csv_in_pieces(api: Api, monkeypatch) -> None:
    from service import exports

    cid = _finished_campaign(api)
    monkeypatch.setattr(exports, "CSV_PIECE_ROWS", 3)  # 20 trials: 7 pieces
    pieces = list(exports.stream_csv(api.ctx, cid, "trials"))
    whole, _ = api.ctx.db.read(lambda s: exports.export_campaign(s, cid, fmt="csv", level="trials"))
    assert len(pieces) == 7 and "".join(pieces) == whole
    assert len(list(csv.DictReader(io.StringIO(whole)))) == 20
    for level in exports.CSV_LEVELS:
        r = api.get(f"/api/v1/campaigns/{cid}/export?format=csv&level={level}")
        assert "content-length" not in r.headers  # streamed
        assert (
            r.text
            == api.ctx.db.read(lambda s, lv=level: exports.export_campaign(s, cid, fmt="csv", level=lv))[0]
        )
    r = api.get("/api/v1/campaigns/999999/export?format=csv&level=trials")
    assert r.status_code == 404 and r.json()["code"] == "campaign_not_found", r.text


def test_csv_cells_a_spreadsheet_would_run_as_formulas_are_quoted(api: Api) -> None:
    from service.spreadsheet import FORMULA_PREFIXES, cell

    c = api.post("/api/v1/campaigns", small_campaign(auto_fabricate=False)).json()
    w0 = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    note = '=HYPERLINK("http://evil.example","open")'
    assert api.post(f"/api/v1/wafers/{w0['id']}/order", {"notes": note}).status_code == 200
    r = api.get(f"/api/v1/campaigns/{c['id']}/export?format=csv&level=wafers")
    assert next(iter(csv.DictReader(io.StringIO(r.text))))["notes"] == "'" + note
    # the JSON export keeps the text as typed
    assert api.get(f"/api/v1/campaigns/{c['id']}/export").json()["wafers"][0]["notes"] == note
    for prefix in FORMULA_PREFIXES:
        assert cell(prefix + "1+2") == "'" + prefix + "1+2"
    assert cell("PO 7") == "PO 7" and cell(-1.5) == -1.5 and cell(3) == 3 and cell("") == ""
