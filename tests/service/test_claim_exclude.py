"""A claim may name robots not to grant (``exclude_robot_ids``: an operator skipped them, issue 12 item 5),
and a grant names the part as the lab does (campaign name, wafer index), on SQLite and PostgreSQL."""

from __future__ import annotations

from typing import Any

import pytest
from service_helpers import Api, db_session, small_campaign
from sqlalchemy import func, select

from service.models import Claim, Event
from service.schemas import EXCLUDE_MAX


def _counts(api: Api) -> tuple[int, int]:
    """(claims, events) in the database."""
    with db_session(api) as s:
        return (
            s.scalar(select(func.count()).select_from(Claim)) or 0,
            s.scalar(select(func.count()).select_from(Event)) or 0,
        )


def _campaign(api: Api) -> tuple[dict[str, Any], list[int]]:
    r = api.post("/api/v1/campaigns", small_campaign(name="hexa-2", wafer_capacity=2))
    assert r.status_code == 201, r.text
    campaign = r.json()
    robots = api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"][0]["robots"]
    return campaign, [rb["id"] for rb in robots]


def _claim(api: Api, **extra: Any) -> Any:
    return api.post(
        "/api/v1/claims", {"worker_name": "stand-1", "evaluator": "manual"} | extra, role="worker"
    )


def test_a_claim_passes_over_the_excluded_robots_and_the_grant_names_the_part(api: Api) -> None:
    campaign, (first, second) = _campaign(api)
    r = _claim(api, exclude_robot_ids=[first])
    assert r.status_code == 201, r.text
    grant = r.json()
    assert grant["robot"]["id"] == second
    assert grant["campaign_name"] == "hexa-2" and grant["wafer_index"] == 0 and grant["robot"]["slot"] == 1
    # the only ready robot left is excluded: nothing to grant
    assert _claim(api, exclude_robot_ids=[first]).status_code == 204
    # without the exclusion it is granted
    r = _claim(api, exclude_robot_ids=[])
    assert r.status_code == 201 and r.json()["robot"]["id"] == first, r.text
    assert campaign["name"] == "hexa-2"


@pytest.mark.parametrize(
    ("exclude", "where"),
    [
        (["one"], "exclude_robot_ids"),
        ([0], "exclude_robot_ids"),
        ([-3], "exclude_robot_ids"),
        ([2**31], "exclude_robot_ids"),
        ([True], "exclude_robot_ids"),
        ([1.5], "exclude_robot_ids"),
        ("1,2", "exclude_robot_ids"),
        ({"id": 1}, "exclude_robot_ids"),
        (list(range(1, EXCLUDE_MAX + 2)), "exclude_robot_ids"),
    ],
)
def test_a_bad_exclusion_is_a_422_with_a_message_and_claims_nothing(
    api: Api, exclude: Any, where: str
) -> None:
    _campaign(api)
    before = _counts(api)
    r = _claim(api, exclude_robot_ids=exclude)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["message"] and where in r.text
    assert _counts(api) == before
