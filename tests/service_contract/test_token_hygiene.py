"""S2: token hygiene. No plaintext token in the database (file, WAL, dump) or in the logs; tokens are
at least 32 random bytes, compared in constant time, and shown once."""

from __future__ import annotations

import base64
import inspect
import logging
import subprocess
from pathlib import Path

import pytest
from contract_helpers import seed
from service_helpers import Api, trial_body
from sqlalchemy import select

from service import auth
from service.models import ApiToken


def _database_bytes(api: Api, db_url: str) -> bytes:
    """Everything the database holds, as bytes: the SQLite files (main, WAL, shm) or a ``pg_dump``."""
    if db_url.startswith("sqlite"):
        path = Path(db_url.removeprefix("sqlite:///"))
        files = [path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")]
        data = b"".join(f.read_bytes() for f in files if f.exists())
        assert data, "no database file found"
        return data
    libpq = db_url.replace("postgresql+psycopg://", "postgresql://", 1)
    out = subprocess.run(["pg_dump", "--no-owner", libpq], capture_output=True, check=True, timeout=120)
    assert b"api_token" in out.stdout, "the dump holds no api_token table"
    return out.stdout


def _use_the_api(api: Api, tokens: list[str]) -> None:
    """Exercise every kind of write with the given tokens, including refused and failing requests."""
    seeded = seed(api)
    for token in tokens:
        headers = {"Authorization": f"Bearer {token}"}
        api.client.get("/api/v1/campaigns", headers=headers)
        r = api.client.post(
            "/api/v1/claims", json={"campaign_id": seeded.auto_campaign["id"]}, headers=headers
        )
        if r.status_code == 201:
            grant = r.json()
            api.client.post(
                f"/api/v1/claims/{grant['claim_id']}/trials", json=trial_body(grant, 0, 1.0), headers=headers
            )
            api.client.post(
                f"/api/v1/claims/{grant['claim_id']}/complete",
                json={"epoch": grant["epoch"]},
                headers=headers,
            )
        # in the query string (refused): still never stored
        api.client.get("/api/v1/campaigns", params={"token": token})


def test_database_holds_no_plaintext_token(api: Api, db_url: str) -> None:
    created = []
    for role in ("worker", "staff", "admin", "worker"):
        r = api.post("/api/v1/tokens", {"role": role, "name": f"hygiene-{role}"}, role="admin")
        assert r.status_code == 201, r.text
        created.append(r.json()["token"])
    r = api.post(
        f"/api/v1/tokens/{api.get('/api/v1/tokens', role='admin').json()[-1]['id']}/revoke", role="admin"
    )
    assert r.status_code == 200
    plaintexts = [*api.tokens.values(), *created]
    _use_the_api(api, [api.tokens["worker"], created[0], api.tokens["staff"]])
    api.ctx.db.dispose()  # flush nothing pending in pooled connections
    data = _database_bytes(api, db_url)
    assert auth.TOKEN_PREFIX.encode() not in data
    for token in plaintexts:
        assert token.encode() not in data
        assert token[len(auth.TOKEN_PREFIX) :].encode() not in data  # not even without its prefix
    # what is stored is the sha256 of each token
    stored = api.ctx.db.read(lambda s: set(s.scalars(select(ApiToken.token_hash))))
    assert {auth.hash_token(t) for t in plaintexts} <= stored


def test_logs_hold_no_plaintext_token(api: Api, caplog: pytest.LogCaptureFixture) -> None:
    unknown = auth.TOKEN_PREFIX + "B" * 43
    with caplog.at_level(logging.DEBUG):
        _use_the_api(api, [api.tokens["worker"], api.tokens["staff"], unknown])
        api.client.get("/api/v1/campaigns", headers={"Authorization": f"Basic {api.tokens['admin']}"})
    # the server's records only: httpx's own request log is the test client's, not the server's
    server = [r for r in caplog.records if not r.name.startswith(("httpx", "httpcore"))]
    text = "\n".join(f"{r.name} {r.getMessage()} {r.args!r} {r.exc_text or ''}" for r in server)
    for token in [*api.tokens.values(), unknown]:
        assert token not in text
    assert auth.TOKEN_PREFIX not in text


def test_tokens_are_at_least_32_random_bytes() -> None:
    tokens = [auth.new_token() for _ in range(2000)]
    assert len(set(tokens)) == len(tokens)
    raw = []
    for token in tokens:
        assert token.startswith(auth.TOKEN_PREFIX)
        body = token[len(auth.TOKEN_PREFIX) :]
        decoded = base64.urlsafe_b64decode(body + "=" * (-len(body) % 4))
        assert len(decoded) >= 32
        raw.append(decoded)
    # a crude randomness check: every byte value appears, and byte frequencies are near uniform
    blob = b"".join(raw)
    counts = [blob.count(bytes([b])) for b in range(256)]
    expected = len(blob) / 256
    assert min(counts) > 0.7 * expected and max(counts) < 1.3 * expected


def test_comparison_is_constant_time_and_secret_is_shown_once(api: Api) -> None:
    assert "hmac.compare_digest" in inspect.getsource(auth.authenticate)
    r = api.post("/api/v1/tokens", {"role": "worker", "name": "once"}, role="admin")
    assert r.status_code == 201 and r.json()["token"].startswith(auth.TOKEN_PREFIX)
    listed = api.get("/api/v1/tokens", role="admin").json()
    assert listed and all(t["token"] is None for t in listed)
    revoked = api.post(f"/api/v1/tokens/{r.json()['id']}/revoke", role="admin").json()
    assert revoked["token"] is None
