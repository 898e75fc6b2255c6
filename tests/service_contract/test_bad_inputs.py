"""S4: the bad-input list. Each case gets a 4xx with a stable error code, never a 5xx, and writes
nothing: every row of every table is compared before and after each case.

All cases run against one seeded database per backend (a valid claim of worker A, worker B's claim,
a released, a completed, a lapsed and a reaped claim), in one test per backend, and the failures are
reported together.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from contract_helpers import Seeded, db_snapshot, seed, snapshot_diff
from service_helpers import Api, small_campaign, trial_body

from service import claims as claim_cases

MB = 1024 * 1024


@dataclass
class State:
    """The seeded database the cases run against."""

    api: Api
    seeded: Seeded
    claims: dict[str, dict[str, Any]] = field(default_factory=dict)

    def trial(self, which: str = "valid", **overrides: Any) -> dict[str, Any]:
        """A valid trial body for one of the claims (a fresh trial id at a fresh index)."""
        grant = self.seeded.grant if which == "valid" else self.claims[which]
        return trial_body(grant, 3, 0.5) | overrides  # (index 3: the last of the budget of 4)

    def claim_path(self, which: str = "valid", action: str = "trials") -> str:
        """``/api/v1/claims/{id}/{action}`` of one of the claims."""
        claim_id = self.seeded.claim_id if which == "valid" else self.claims[which]["claim_id"]
        return f"/api/v1/claims/{claim_id}/{action}"


@dataclass(frozen=True)
class Case:
    """One bad request and the answer it must get.

    Attributes:
        name: What is wrong with it.
        status: The expected HTTP status.
        code: The expected ``ErrorBody.code``.
        build: ``state -> keyword arguments of TestClient.request`` (method, url, json|content, headers).
        role: Whose token the request carries.
    """

    name: str
    status: int
    code: str
    build: Callable[[State], dict[str, Any]]
    role: str = "worker"


def _post(path: Callable[[State], str], body: Callable[[State], Any]) -> Callable[[State], dict[str, Any]]:
    return lambda s: {"method": "POST", "url": path(s), "json": body(s)}


def _raw(
    path: Callable[[State], str], content: Callable[[State], bytes], ctype: str = "application/json"
) -> Callable[[State], dict[str, Any]]:
    return lambda s: {
        "method": "POST",
        "url": path(s),
        "content": content(s),
        "headers": {"Content-Type": ctype},
    }


def _get(url: Callable[[State], str]) -> Callable[[State], dict[str, Any]]:
    return lambda s: {"method": "GET", "url": url(s)}


def _trial_with_literal(literal: str) -> Callable[[State], bytes]:
    """A trial body whose reward is a raw JSON token (``NaN``, ``1e309``...), not a Python value."""

    def build(s: State) -> bytes:
        text = json.dumps(s.trial(reward="__REWARD__"))
        return text.replace('"__REWARD__"', literal).encode()

    return build


def _nested(depth: int) -> Callable[[State], bytes]:
    return lambda s: (
        json.dumps(s.trial() | {"metrics": "__X__"}).replace('"__X__"', "[" * depth + "]" * depth).encode()
    )


_TRIALS = lambda s: s.claim_path()  # noqa: E731
_CLAIMS = lambda s: "/api/v1/claims"  # noqa: E731
_CAMPAIGNS = lambda s: "/api/v1/campaigns"  # noqa: E731
_HEARTBEAT = lambda s: s.claim_path(action="heartbeat")  # noqa: E731


def _campaign(**overrides: Any) -> Callable[[State], dict[str, Any]]:
    return lambda s: small_campaign(**overrides)


def _without(key: str) -> Callable[[State], dict[str, Any]]:
    return lambda s: {k: v for k, v in s.trial().items() if k != key}


def _cases() -> Iterator[Case]:
    # --- non-finite and out-of-range numbers
    for literal in ("NaN", "Infinity", "-Infinity"):
        yield Case(
            f"reward {literal} (JSON literal)",
            422,
            "finite_number",
            _raw(_TRIALS, _trial_with_literal(literal)),
        )
    for text in ("NaN", "Infinity", "-Infinity", "nan", "inf"):
        yield Case(
            f"reward {text!r} (string)",
            422,
            "value_error",
            _post(_TRIALS, lambda s, t=text: s.trial(reward=t)),
        )
    yield Case(
        "reward 1e309 (overflows to inf)", 422, "finite_number", _raw(_TRIALS, _trial_with_literal("1e309"))
    )
    yield Case("reward -1e309", 422, "finite_number", _raw(_TRIALS, _trial_with_literal("-1e309")))
    # finite, but beyond REWARD_BOUND (1e308 to 1.8e308 used to pass the schema and fail the CHECK: a 500)
    yield Case("reward 1.5e308", 422, "less_than_equal", _post(_TRIALS, lambda s: s.trial(reward=1.5e308)))
    beyond = {"dx": -1e308}
    yield Case("metric -1e308", 422, "greater_than_equal", _post(_TRIALS, lambda s: s.trial(metrics=beyond)))
    yield Case(
        "metric NaN literal",
        422,
        "finite_number",
        _raw(_TRIALS, lambda s: json.dumps(s.trial()).replace('"dx": 0.5', '"dx": NaN').encode()),
    )
    yield Case(
        "controller value Infinity",
        422,
        "finite_number",
        _raw(
            _TRIALS,
            lambda s: json.dumps(s.trial(controller=["__C__"] * 8)).replace('"__C__"', "Infinity").encode(),
        ),
    )
    # --- wrong types
    yield Case(
        "reward as a numeric string", 422, "value_error", _post(_TRIALS, lambda s: s.trial(reward="1.5"))
    )
    yield Case("reward as a string", 422, "value_error", _post(_TRIALS, lambda s: s.trial(reward="high")))
    yield Case("reward true", 422, "value_error", _post(_TRIALS, lambda s: s.trial(reward=True)))
    yield Case("reward false", 422, "value_error", _post(_TRIALS, lambda s: s.trial(reward=False)))
    yield Case("reward null", 422, "value_error", _post(_TRIALS, lambda s: s.trial(reward=None)))
    yield Case("reward as a list", 422, "float_type", _post(_TRIALS, lambda s: s.trial(reward=[1.0])))
    yield Case("index true", 422, "value_error", _post(_TRIALS, lambda s: s.trial(index=True)))
    yield Case("index 1.5", 422, "int_from_float", _post(_TRIALS, lambda s: s.trial(index=1.5)))
    yield Case("epoch as a string", 422, "value_error", _post(_HEARTBEAT, lambda s: {"epoch": "1"}))
    yield Case("phase unknown", 422, "enum", _post(_TRIALS, lambda s: s.trial(phase="final")))
    yield Case("body is a JSON list", 422, "model_attributes_type", _post(_HEARTBEAT, lambda s: [1]))
    yield Case("body is a JSON string", 422, "model_attributes_type", _post(_HEARTBEAT, lambda s: "epoch"))
    yield Case("body is JSON null", 422, "model_attributes_type", _raw(_HEARTBEAT, lambda s: b"null"))
    yield Case(
        "controller as a dict", 422, "list_type", _post(_TRIALS, lambda s: s.trial(controller={"a": 1}))
    )
    # found by Schemathesis (S3): pydantic's lax mode coerced these
    yield Case(
        "release failed: 0",
        422,
        "bool_type",
        _post(
            lambda s: s.claim_path(action="release"),
            lambda s: {"epoch": s.seeded.grant["epoch"], "failed": 0},
        ),
    )
    yield Case("wall_s false", 422, "value_error", _post(_TRIALS, lambda s: s.trial(wall_s=False)))
    yield Case(
        "auto_fabricate 'true'",
        422,
        "bool_type",
        _post(_CAMPAIGNS, _campaign(auto_fabricate="true")),
        role="staff",
    )
    yield Case(
        "wafer_capacity '5'",
        422,
        "value_error",
        _post(_CAMPAIGNS, _campaign(wafer_capacity="5")),
        role="staff",
    )
    yield Case("lease_s true", 422, "value_error", _post(_CAMPAIGNS, _campaign(lease_s=True)), role="staff")
    yield Case("campaign_id filter true", 422, "value_error", _post(_CLAIMS, lambda s: {"campaign_id": True}))
    # --- extra fields (mass assignment)
    for extra in ("status", "worker_id", "best_reward", "created_by", "robot_id", "claim_id", "id"):
        yield Case(
            f"trial with extra field {extra}",
            422,
            "extra_forbidden",
            _post(_TRIALS, lambda s, e=extra: s.trial(**{e: 1})),
        )
    for extra in ("epoch", "status", "worker_id", "token_id"):
        yield Case(
            f"claim request with extra field {extra}",
            422,
            "extra_forbidden",
            _post(_CLAIMS, lambda s, e=extra: {e: 1}),
        )
    for extra in ("status", "best_reward", "created_by", "id", "code_version"):
        yield Case(
            f"campaign with extra field {extra}",
            422,
            "extra_forbidden",
            _post(_CAMPAIGNS, lambda s, e=extra: small_campaign() | {e: "x"}),
            role="staff",
        )
    yield Case(
        "heartbeat with extra field lease_expires_at",
        422,
        "extra_forbidden",
        _post(_HEARTBEAT, lambda s: {"epoch": 1, "lease_expires_at": "2999-01-01T00:00:00Z"}),
    )
    yield Case(
        "extra field in provenance",
        422,
        "extra_forbidden",
        _post(_TRIALS, lambda s: s.trial(provenance={"kind": "sim", "worker_id": 3})),
    )
    # --- missing fields
    for key in ("epoch", "trial_id", "index", "controller", "reward", "phase"):
        yield Case(f"trial without {key}", 422, "missing", _post(_TRIALS, _without(key)))
    yield Case("heartbeat without epoch", 422, "missing", _post(_HEARTBEAT, lambda s: {}))
    yield Case("heartbeat without a body", 422, "missing", lambda s: {"method": "POST", "url": _HEARTBEAT(s)})
    yield Case(
        "campaign without name",
        422,
        "missing",
        _post(_CAMPAIGNS, lambda s: {k: v for k, v in small_campaign().items() if k != "name"}),
        role="staff",
    )
    # --- integer limits
    yield Case("index 2**63", 422, "less_than_equal", _post(_TRIALS, lambda s: s.trial(index=2**63)))
    yield Case(
        "index 10**400",
        422,
        "less_than_equal",
        _raw(_TRIALS, lambda s: json.dumps(s.trial(index=10**400)).encode()),
    )
    yield Case("epoch 2**63", 422, "less_than_equal", _post(_HEARTBEAT, lambda s: {"epoch": 2**63}))
    yield Case("seed 2**63", 422, "less_than_equal", _post(_CAMPAIGNS, _campaign(seed=2**63)), role="staff")
    yield Case(
        "claim id 2**63 in the path",
        422,
        "less_than_equal",
        _post(lambda s: f"/api/v1/claims/{2**63}/heartbeat", lambda s: {"epoch": 1}),
    )
    yield Case(
        "campaign id 2**64 in a read", 422, "less_than_equal", _get(lambda s: f"/api/v1/campaigns/{2**64}")
    )
    yield Case("negative index", 422, "greater_than_equal", _post(_TRIALS, lambda s: s.trial(index=-1)))
    yield Case("negative epoch", 422, "greater_than_equal", _post(_HEARTBEAT, lambda s: {"epoch": -1}))
    yield Case("epoch 0", 422, "greater_than_equal", _post(_HEARTBEAT, lambda s: {"epoch": 0}))
    yield Case(
        "negative claim id in the path",
        422,
        "greater_than_equal",
        _post(lambda s: "/api/v1/claims/-1/heartbeat", lambda s: {"epoch": 1}),
    )
    yield Case("robot id 0", 422, "greater_than_equal", _get(lambda s: "/api/v1/robots/0"))
    yield Case(
        "negative defective slot",
        422,
        "greater_than_equal",
        _post(
            lambda s: f"/api/v1/wafers/{s.seeded.wafer_id}/fabricated", lambda s: {"defective_slots": [-1]}
        ),
        role="staff",
    )
    yield Case(
        "negative wafer capacity",
        422,
        "greater_than_equal",
        _post(_CAMPAIGNS, _campaign(wafer_capacity=-3)),
        role="staff",
    )
    yield Case(
        "negative campaign_id filter",
        422,
        "greater_than_equal",
        _post(_CLAIMS, lambda s: {"campaign_id": -5}),
    )
    yield Case(
        "page size 0",
        422,
        "greater_than_equal",
        _get(lambda s: f"/api/v1/campaigns/{s.seeded.auto_campaign['id']}/trials?limit=0"),
    )
    yield Case(
        "page size above the cap",
        422,
        "less_than_equal",
        _get(lambda s: f"/api/v1/campaigns/{s.seeded.auto_campaign['id']}/trials?limit=1000001"),
    )
    yield Case(
        "negative cursor",
        422,
        "greater_than_equal",
        _get(lambda s: f"/api/v1/campaigns/{s.seeded.auto_campaign['id']}/trials?after=-1"),
    )
    # --- durations and times
    yield Case("negative wall_s", 422, "greater_than_equal", _post(_TRIALS, lambda s: s.trial(wall_s=-1.0)))
    yield Case(
        "wall_s far in the future (1e12 s)",
        422,
        "less_than_equal",
        _post(_TRIALS, lambda s: s.trial(wall_s=1e12)),
    )
    yield Case(
        "negative lease", 422, "greater_than_equal", _post(_CAMPAIGNS, _campaign(lease_s=-5)), role="staff"
    )
    yield Case(
        "lease of 1e12 s", 422, "less_than_equal", _post(_CAMPAIGNS, _campaign(lease_s=1e12)), role="staff"
    )
    # --- strings: empty, huge, control characters
    yield Case("empty worker name", 422, "string_too_short", _post(_CLAIMS, lambda s: {"worker_name": ""}))
    yield Case(
        "empty campaign name", 422, "string_too_short", _post(_CAMPAIGNS, _campaign(name="")), role="staff"
    )
    yield Case("empty trial_id", 422, "uuid_parsing", _post(_TRIALS, lambda s: s.trial(trial_id="")))
    yield Case("empty phase", 422, "enum", _post(_TRIALS, lambda s: s.trial(phase="")))
    yield Case("empty controller", 422, "too_short", _post(_TRIALS, lambda s: s.trial(controller=[])))
    yield Case(
        "1 MB notes",
        422,
        "string_too_long",
        _post(_CAMPAIGNS, _campaign(notes="n" * 1_000_000)),
        role="staff",
    )
    yield Case(
        "1 MB worker name", 422, "string_too_long", _post(_CLAIMS, lambda s: {"worker_name": "w" * 1_000_000})
    )
    yield Case(
        "10 MB string",
        413,
        "body_too_large",
        _post(_CAMPAIGNS, _campaign(notes="n" * (10 * MB))),
        role="staff",
    )
    yield Case(
        "NUL (\\u0000) in a worker name",
        422,
        "string_pattern_mismatch",
        _post(_CLAIMS, lambda s: {"worker_name": "a\x00b"}),
    )
    yield Case(
        "NUL in campaign notes",
        422,
        "string_pattern_mismatch",
        _post(_CAMPAIGNS, _campaign(notes="x\x00y")),
        role="staff",
    )
    yield Case(
        "NUL in an operator name",
        422,
        "string_pattern_mismatch",
        _post(
            lambda s: f"/api/v1/robots/{s.seeded.robot_id}/trials",
            lambda s: {"controller": s.trial()["controller"], "reward": 1.0, "operator": "\x00"},
        ),
        role="staff",
    )
    yield Case(
        "raw NUL byte inside a JSON string",
        400,
        "malformed_json",
        _raw(_CLAIMS, lambda s: b'{"worker_name": "a\x00b"}'),
    )
    # --- body size, nesting, encoding, media type, syntax
    yield Case(
        "body above the cap (2 MB)",
        413,
        "body_too_large",
        _raw(_CLAIMS, lambda s: b'{"worker_name": "' + b"w" * (2 * MB) + b'"}'),
    )
    yield Case(
        "chunked body above the cap",
        413,
        "body_too_large",
        lambda s: {
            "method": "POST",
            "url": "/api/v1/claims",
            "content": (b"x" * 65536 for _ in range(32)),
            "headers": {"Content-Type": "application/json"},
        },
    )
    yield Case("JSON nested 10,000 deep", 400, "json_too_deep", _raw(_TRIALS, _nested(10_000)))
    yield Case("JSON nested 100 deep", 400, "json_too_deep", _raw(_TRIALS, _nested(100)))
    yield Case(
        "Content-Type text/plain",
        415,
        "unsupported_media_type",
        _raw(_HEARTBEAT, lambda s: b'{"epoch": 1}', "text/plain"),
    )
    yield Case(
        "Content-Type form",
        415,
        "unsupported_media_type",
        _raw(_HEARTBEAT, lambda s: b"epoch=1", "application/x-www-form-urlencoded"),
    )
    yield Case(
        "Content-Type multipart",
        415,
        "unsupported_media_type",
        _raw(_HEARTBEAT, lambda s: b"--x\r\n\r\n1\r\n--x--", "multipart/form-data; boundary=x"),
    )
    yield Case(
        "no Content-Type",
        415,
        "unsupported_media_type",
        lambda s: {"method": "POST", "url": _HEARTBEAT(s), "content": b'{"epoch": 1}'},
    )
    yield Case("invalid UTF-8", 400, "invalid_utf8", _raw(_CLAIMS, lambda s: b'{"worker_name": "\xff\xfe"}'))
    yield Case(
        "overlong UTF-8 encoding of '/'",
        400,
        "invalid_utf8",
        _raw(_CLAIMS, lambda s: b'{"worker_name": "\xc0\xaf"}'),
    )
    yield Case(
        "UTF-16 body", 400, "invalid_utf8", _raw(_CLAIMS, lambda s: '{"worker_name": "a"}'.encode("utf-16"))
    )
    yield Case(
        "duplicate JSON keys", 400, "duplicate_key", _raw(_HEARTBEAT, lambda s: b'{"epoch": 1, "epoch": 2}')
    )
    yield Case("truncated JSON", 400, "malformed_json", _raw(_HEARTBEAT, lambda s: b'{"epoch": 1'))
    yield Case(
        "trailing garbage after JSON", 400, "malformed_json", _raw(_HEARTBEAT, lambda s: b'{"epoch": 1} x')
    )
    # --- malformed ids
    yield Case(
        "non-numeric claim id",
        422,
        "int_parsing",
        _post(lambda s: "/api/v1/claims/abc/heartbeat", lambda s: {"epoch": 1}),
    )
    yield Case(
        "UUID as claim id",
        422,
        "int_parsing",
        _post(lambda s: f"/api/v1/claims/{uuid.uuid4()}/trials", lambda s: s.trial()),
    )
    yield Case("float robot id", 422, "int_parsing", _get(lambda s: "/api/v1/robots/1.5"))
    yield Case(
        "malformed trial_id",
        422,
        "uuid_parsing",
        _post(_TRIALS, lambda s: s.trial(trial_id="0b8f7a64-3c1e-4f7e-9a51-2f4f7d7e0c1")),
    )
    yield Case(
        "trial_id not a UUID",
        422,
        "uuid_parsing",
        _post(_TRIALS, lambda s: s.trial(trial_id="'; DROP TABLE claim; --")),
    )
    yield Case(
        "unknown claim id",
        404,
        "claim_not_found",
        _post(lambda s: "/api/v1/claims/999999/heartbeat", lambda s: {"epoch": 1}),
    )
    yield Case(
        "unknown wafer id",
        404,
        "wafer_not_found",
        _post(lambda s: "/api/v1/wafers/999999/order", lambda s: {}),
        role="staff",
    )
    # --- huge lists
    yield Case(
        "controller with 10**6 items",
        413,
        "body_too_large",
        _raw(_TRIALS, lambda s: json.dumps(s.trial(controller=[0] * 10**6)).encode()),
    )
    yield Case(
        "controller with 300,000 items",
        422,
        "too_long",
        _raw(_TRIALS, lambda s: json.dumps(s.trial(controller=[0] * 300_000)).encode()),
    )
    yield Case(
        "300,000 defective slots",
        422,
        "too_long",
        _raw(
            lambda s: f"/api/v1/wafers/{s.seeded.wafer_id}/fabricated",
            lambda s: json.dumps({"defective_slots": [0] * 300_000}).encode(),
        ),
        role="staff",
    )
    yield Case(
        "a metrics mapping of 10,000 entries",
        422,
        "too_long",
        _post(_TRIALS, lambda s: s.trial(metrics={f"m{i}": 1.0 for i in range(10_000)})),
    )
    # --- domain checks
    yield Case(
        "controller outside its space",
        422,
        "controller_out_of_space",
        _post(_TRIALS, lambda s: s.trial(controller=[1e6] * 8)),
    )
    yield Case(
        "controller of the wrong length",
        422,
        "controller_out_of_space",
        _post(_TRIALS, lambda s: s.trial(controller=[1.0] * 3)),
    )
    yield Case(
        "n_init above trials_per_robot",
        422,
        "value_error",
        _post(_CAMPAIGNS, _campaign(trials_per_robot=2, n_init_controllers=5)),
        role="staff",
    )
    yield Case(
        "space with low >= high",
        422,
        "value_error",
        _post(_CAMPAIGNS, _campaign(morphology_space=[{"name": "a", "low": 1.0, "high": 1.0}])),
        role="staff",
    )
    yield Case("unknown strategy", 422, "enum", _post(_CAMPAIGNS, _campaign(strategy="grid")), role="staff")
    yield Case(
        "defective slot not on the wafer",
        422,
        "slot_out_of_range",
        _post(
            lambda s: f"/api/v1/wafers/{s.seeded.wafer_id}/fabricated", lambda s: {"defective_slots": [63]}
        ),
        role="staff",
    )
    # --- the claim's state
    yield Case(
        "trial on a released claim",
        409,
        "claim_not_active",
        _post(lambda s: s.claim_path("released"), lambda s: s.trial("released")),
    )
    yield Case(
        "trial on a completed claim",
        409,
        "claim_not_active",
        _post(lambda s: s.claim_path("completed"), lambda s: s.trial("completed")),
    )
    yield Case(
        "trial on a lapsed claim",
        409,
        "lease_expired",
        _post(lambda s: s.claim_path("lapsed"), lambda s: s.trial("lapsed")),
    )
    yield Case(
        "trial on a reaped claim",
        409,
        "claim_not_active",
        _post(lambda s: s.claim_path("reaped"), lambda s: s.trial("reaped")),
    )
    yield Case(
        "trial on another worker's claim",
        403,
        "not_claim_owner",
        _post(lambda s: s.claim_path("other"), lambda s: s.trial("other")),
    )
    yield Case(
        "heartbeat on another worker's claim",
        403,
        "not_claim_owner",
        _post(lambda s: s.claim_path("other", "heartbeat"), lambda s: {"epoch": s.claims["other"]["epoch"]}),
    )
    yield Case(
        "complete another worker's claim",
        403,
        "not_claim_owner",
        _post(lambda s: s.claim_path("other", "complete"), lambda s: {"epoch": s.claims["other"]["epoch"]}),
    )
    yield Case(
        "stale epoch",
        409,
        "stale_epoch",
        _post(_TRIALS, lambda s: s.trial(epoch=s.seeded.grant["epoch"] + 1)),
    )
    yield Case(
        "heartbeat on a lapsed claim",
        409,
        "lease_expired",
        _post(
            lambda s: s.claim_path("lapsed", "heartbeat"), lambda s: {"epoch": s.claims["lapsed"]["epoch"]}
        ),
    )
    yield Case(  # (the same complete at its epoch is a lost answer's retry: 200, tests/service/test_claims.py)
        "complete a completed claim at another epoch",
        409,
        "claim_not_active",
        _post(
            lambda s: s.claim_path("completed", "complete"),
            lambda s: {"epoch": s.claims["completed"]["epoch"] + 1},
        ),
    )
    yield Case(
        "release a completed claim",
        409,
        "claim_not_active",
        _post(
            lambda s: s.claim_path("completed", "release"),
            lambda s: {"epoch": s.claims["completed"]["epoch"]},
        ),
    )
    yield Case(
        "same trial_id, another reward",
        409,
        "idempotency_conflict",
        _post(_TRIALS, lambda s: s.seeded.trial | {"reward": 2.0}),
    )
    yield Case(
        "same trial_id, another controller",
        409,
        "idempotency_conflict",
        _post(
            _TRIALS,
            lambda s: s.seeded.trial | {"controller": [c * 0.99 for c in s.seeded.trial["controller"]]},
        ),
    )
    yield Case(
        "new trial_id at a taken index",
        409,
        "trial_index_taken",
        _post(_TRIALS, lambda s: s.seeded.trial | {"trial_id": str(uuid.uuid4())}),
    )
    yield Case(
        "a completed claim's trial, another reward",
        409,
        "idempotency_conflict",
        _post(
            lambda s: s.claim_path("completed"), lambda s: s.claims["completed"]["posted"] | {"reward": -1.0}
        ),
    )
    yield Case(
        "complete a claim without trials",
        409,
        "no_trials",
        _post(lambda s: s.claim_path("empty", "complete"), lambda s: {"epoch": s.claims["empty"]["epoch"]}),
    )
    yield Case(
        "order a fabricated wafer",
        409,
        "invalid_transition",
        _post(lambda s: f"/api/v1/wafers/{s.seeded.grant['robot']['wafer_id']}/order", lambda s: {}),
        role="staff",
    )
    yield Case(
        "manual trial on a claimed robot",
        409,
        "robot_not_testable",
        _post(
            lambda s: f"/api/v1/robots/{s.seeded.robot_id}/trials",
            lambda s: {"controller": s.trial()["controller"], "reward": 1.0, "operator": "op"},
        ),
        role="staff",
    )
    yield Case(
        "manual trial on an unfabricated robot",
        409,
        "robot_not_testable",
        _post(
            lambda s: f"/api/v1/robots/{s.claims['unfabricated_robot']}/trials",
            lambda s: {"controller": s.trial()["controller"], "reward": 1.0, "operator": "op"},
        ),
        role="staff",
    )


CASES = list(_cases())


def _setup(api: Api) -> State:
    """Seed the database and put claims in each state the cases need."""
    seeded = seed(api)
    state = State(api=api, seeded=seeded)
    auto_id = seeded.auto_campaign["id"]

    def claim(role: str = "worker", campaign_id: int = auto_id) -> dict[str, Any]:
        r = api.post("/api/v1/claims", {"campaign_id": campaign_id}, role=role)
        assert r.status_code == 201, r.text
        return r.json()

    state.claims["other"] = claim("worker_b")
    released = claim()
    assert (
        api.post(
            released["claim_id"] and f"/api/v1/claims/{released['claim_id']}/release",
            {"epoch": released["epoch"]},
            role="worker",
        ).status_code
        == 200
    )
    state.claims["released"] = released
    completed = claim()
    body = trial_body(completed, 0, 0.75)
    assert api.post(f"/api/v1/claims/{completed['claim_id']}/trials", body, role="worker").status_code == 201
    assert (
        api.post(
            f"/api/v1/claims/{completed['claim_id']}/complete", {"epoch": completed["epoch"]}, role="worker"
        ).status_code
        == 200
    )
    state.claims["completed"] = completed | {"posted": body}
    state.claims["empty"] = claim()
    # a short-lease campaign: one claim reaped, one lapsed but not yet reaped
    r = api.post(
        "/api/v1/campaigns", small_campaign(name="short", strategy="random", lease_s=0.5, max_attempts=5)
    )
    short_id = r.json()["id"]
    state.claims["reaped"] = claim(campaign_id=short_id)
    api.clock.advance(1.0)
    assert claim_cases.reap_expired(api.ctx) == 1
    state.claims["lapsed"] = claim(campaign_id=short_id)
    api.clock.advance(1.0)
    wafers = api.get(f"/api/v1/campaigns/{seeded.manual_campaign['id']}/wafers").json()["items"]
    state.claims["unfabricated_robot"] = wafers[0]["robots"][0]["id"]
    return state


def test_case_names_are_unique() -> None:
    names = [c.name for c in CASES]
    assert len(names) == len(set(names))
    assert len(CASES) >= 100


def test_bad_inputs_get_a_stable_4xx_and_write_nothing(api: Api) -> None:
    state = _setup(api)
    failures = []
    for case in CASES:
        request = case.build(state)
        headers = {**request.pop("headers", {}), **api.h(case.role)}
        before = db_snapshot(api)
        r = api.client.request(headers=headers, **request)
        try:
            code = r.json().get("code")
        except ValueError:
            code = None
        if r.status_code >= 500:
            failures.append(f"{case.name}: 5xx {r.status_code} {r.text[:300]}")
        elif (r.status_code, code) != (case.status, case.code):
            failures.append(
                f"{case.name}: expected {case.status} {case.code}, got {r.status_code} {code}: {r.text[:300]}"
            )
        changed = snapshot_diff(before, db_snapshot(api))
        if changed:
            failures.append(f"{case.name}: wrote rows {changed}")
    assert not failures, f"{len(failures)} of {len(CASES)} cases failed:\n" + "\n".join(failures)


@pytest.mark.parametrize("backend", ["sqlite"])
def test_the_seeded_state_accepts_the_valid_versions(api: Api) -> None:
    """Guard against vacuous cases: the valid twin of each kind of request succeeds."""
    state = _setup(api)
    assert api.post(state.claim_path(), state.trial(), role="worker").status_code == 201
    assert api.post(state.claim_path(), state.seeded.trial, role="worker").status_code == 200  # the retry
    assert (
        api.post(
            state.claim_path(action="heartbeat"), {"epoch": state.seeded.grant["epoch"]}, role="worker"
        ).status_code
        == 200
    )
    assert api.post("/api/v1/claims", {"worker_name": "a b"}, role="worker").status_code == 201
    assert api.post("/api/v1/campaigns", small_campaign(notes="n" * 4000), role="staff").status_code == 201


#: Import documents with a value a column cannot hold: PostgreSQL refuses them (INTEGER overflow, NUL
#: in text), SQLite stores some of them. Either way: never a 5xx, and a refused import writes nothing.
#: Integers above INTEGER and rewards beyond REWARD_BOUND are refused by the document schema itself, on
#: both databases alike.
IMPORT_MUTATIONS: list[tuple[str, tuple[Any, ...], Any]] = [
    ("robot n_trials 2**40", ("wafers", 0, "robots", 0, "n_trials"), 2**40),
    ("claim epoch 2**40", ("claims", 0, "epoch"), 2**40),
    ("trial claim_epoch 2**40", ("wafers", 0, "robots", 0, "trials", 0, "claim_epoch"), 2**40),
    ("NUL in a claim's worker", ("claims", 0, "worker"), "x\x00y"),
    ("NUL in wafer notes", ("wafers", 0, "notes"), "a\x00b"),
    ("NUL in event data", ("events", 0, "data"), {"a": "\x00"}),
    ("reward 1.7e308 (above the CHECK)", ("wafers", 0, "robots", 0, "trials", 0, "reward"), 1.7e308),
    ("reward 1e308 (beyond REWARD_BOUND)", ("wafers", 0, "robots", 0, "trials", 0, "reward"), 1e308),
    ("wall_s 1e300", ("wafers", 0, "robots", 0, "trials", 0, "wall_s"), 1e300),
]
#: Mutations every backend must refuse with this (status, code).
IMPORT_REFUSED_EVERYWHERE = {
    "robot n_trials 2**40": (422, "less_than_equal"),
    "claim epoch 2**40": (422, "less_than_equal"),
    "trial claim_epoch 2**40": (422, "less_than_equal"),
    "reward 1.7e308 (above the CHECK)": (422, "less_than_equal"),
    "reward 1e308 (beyond REWARD_BOUND)": (422, "less_than_equal"),
}


def test_import_of_unstorable_values_is_never_a_5xx(api: Api, backend: str) -> None:
    seeded = seed(api)
    doc = api.get(f"/api/v1/campaigns/{seeded.auto_campaign['id']}/export").json()
    failures = []
    for name, path, value in IMPORT_MUTATIONS:
        mutated = json.loads(json.dumps(doc))
        node = mutated
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        before = db_snapshot(api)
        r = api.post("/api/v1/campaigns/import", mutated)
        expected = IMPORT_REFUSED_EVERYWHERE.get(name)
        if r.status_code >= 500:
            failures.append(f"{name}: {r.status_code} {r.text[:200]}")
        elif r.status_code != 201:
            if (r.status_code, r.json()["code"]) != (expected or (422, "import_invalid")):
                failures.append(f"{name}: {r.status_code} {r.text[:200]}")
            if snapshot_diff(before, db_snapshot(api)):
                failures.append(f"{name}: a refused import wrote rows")
        elif expected is not None:
            failures.append(f"{name}: answered 201, expected {expected}")
        elif backend == "postgresql" and name.startswith(("NUL in a", "NUL in w")):
            failures.append(f"{name}: PostgreSQL cannot store this, yet the import answered 201")
    assert not failures, "\n".join(failures)
