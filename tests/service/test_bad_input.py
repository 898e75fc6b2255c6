"""The body guard and error mapping: 413, 415, malformed JSON, non-finite numbers, extra fields."""

from __future__ import annotations

import json

import pytest
from service_helpers import Api, small_campaign, trial_body
from sqlalchemy import func, select

from service.models import Campaign, ControllerTrial


def _raw(api: Api, path: str, content: bytes, ctype: str = "application/json", role: str = "staff"):
    return api.client.post(path, content=content, headers=api.h(role) | {"Content-Type": ctype})


def _rows(api: Api) -> tuple[int, int]:
    return api.ctx.db.read(
        lambda s: (
            s.scalar(select(func.count()).select_from(Campaign)),
            s.scalar(select(func.count()).select_from(ControllerTrial)),
        )
    )


@pytest.mark.parametrize(
    ("content", "ctype", "status", "code"),
    [
        (b'{"name": "x"', "application/json", 400, "malformed_json"),
        (b'{"name": "x", "name": "y"}', "application/json", 400, "duplicate_key"),
        (b'{"name": "\xff"}', "application/json", 400, "invalid_utf8"),
        (b'{"name": "x", "seed": NaN}', "application/json", 422, "finite_number"),
        (b'{"name": "x", "lease_s": 1e309}', "application/json", 422, "finite_number"),
        (b"[" * 10_000 + b"]" * 10_000, "application/json", 400, "json_too_deep"),
        (b'{"name": "x"}', "text/plain", 415, "unsupported_media_type"),
        (b'{"name": "x", "status": "complete"}', "application/json", 422, "extra_forbidden"),
        (b'{"name": "a\\u0000b"}', "application/json", 422, "string_pattern_mismatch"),
        (b'{"name": "x", "seed": 9223372036854775808}', "application/json", 422, "less_than_equal"),
        (b'{"name": true}', "application/json", 422, "string_type"),
    ],
)
def test_bad_campaign_bodies(api: Api, content: bytes, ctype: str, status: int, code: str) -> None:
    r = _raw(api, "/api/v1/campaigns", content, ctype)
    assert r.status_code == status, r.text
    assert r.json()["code"] == code and r.json()["message"]
    assert _rows(api) == (0, 0)


def test_body_cap_gives_413(api: Api) -> None:
    big = json.dumps({"name": "x", "notes": "a" * (2 * 1024 * 1024)}).encode()
    r = _raw(api, "/api/v1/campaigns", big)
    assert r.status_code == 413 and r.json()["code"] == "body_too_large"
    assert _rows(api) == (0, 0)


@pytest.mark.parametrize("reward", ["NaN", "Infinity", "-Infinity", '"1.0"', "true", "null", "1e309"])
def test_bad_rewards_are_refused(api: Api, reward: str) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = api.post("/api/v1/claims", {}, role="worker").json()
    body = json.dumps(trial_body(g, 0, 1.0)).replace('"reward": 1.0', f'"reward": {reward}')
    r = _raw(api, f"/api/v1/claims/{g['claim_id']}/trials", body.encode(), role="worker")
    assert 400 <= r.status_code < 500 and r.json()["code"], r.text
    assert _rows(api)[1] == 0


@pytest.mark.parametrize("extra", ["status", "worker_id", "best_reward", "created_by"])
def test_extra_fields_on_trials_are_refused(api: Api, extra: str) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    g = api.post("/api/v1/claims", {}, role="worker").json()
    r = api.post(f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, 0, 1.0) | {extra: 1}, role="worker")
    assert r.status_code == 422 and r.json()["code"] == "extra_forbidden"
    for index in (-1, 2**63):
        r = api.post(
            f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, 0, 1.0) | {"index": index}, role="worker"
        )
        assert r.status_code == 422
    assert _rows(api)[1] == 0


def test_malformed_paths_and_methods(api: Api) -> None:
    assert api.get("/api/v1/robots/-1").status_code == 422
    r = api.client.delete("/api/v1/campaigns", headers=api.h("admin"))
    assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"
    r = api.get("/api/v1/nothing-here")
    assert r.status_code == 404 and r.json()["code"] == "not_found"


def test_tokens_revocation_and_hygiene(api: Api) -> None:
    r = api.post("/api/v1/tokens", {"role": "worker", "name": "lab-pc-9"}, role="admin")
    assert r.status_code == 201
    token = r.json()["token"]
    assert token.startswith("fbl_") and len(token) >= 4 + 43
    h = {"Authorization": f"Bearer {token}"}
    assert api.client.get("/api/v1/campaigns", headers=h).status_code == 200
    assert all(t["token"] is None for t in api.get("/api/v1/tokens", role="admin").json())
    assert api.post("/api/v1/tokens", {"role": "admin", "name": "x"}, role="staff").status_code == 403
    api.post(f"/api/v1/tokens/{r.json()['id']}/revoke", role="admin")
    r = api.client.get("/api/v1/campaigns", headers=h)
    assert r.status_code == 401 and r.json()["code"] == "token_revoked"
    r = api.client.get("/api/v1/campaigns", headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401 and r.json()["code"] == "invalid_token"

    # the database holds no plaintext token
    def dump(s):
        from service.models import ApiToken

        return [t.token_hash for t in s.scalars(select(ApiToken))]

    assert all(not h.startswith("fbl_") for h in api.ctx.db.read(dump))


def test_openapi_documents_every_route_with_examples(api: Api) -> None:
    spec = api.client.get("/openapi.json").json()
    assert "/api/v1/claims/{claim_id}/trials" in spec["paths"]
    schemas = spec["components"]["schemas"]
    for name in (
        "CampaignCreate",
        "TrialReport",
        "FabricationReport",
        "ClaimRequest",
        "Heartbeat",
        "ManualTrial",
    ):
        assert schemas[name].get("examples"), name
    assert spec["components"]["securitySchemes"]
