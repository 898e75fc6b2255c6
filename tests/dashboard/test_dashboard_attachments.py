"""Gait images and the cross-evaluation (Table I): upload checks, roles, serving, the page's data."""

from __future__ import annotations

import base64
import io
import struct
import zlib
from typing import Any

import pytest
from dash_helpers import ScriptedWorker, campaign_body, gait_body, gait_gif, sign_in, wafers_of

from service.dashboard.attachments import image_size, relative_pct
from service.dashboard.errors import GaitInvalid
from service.dashboard.schemas import GAIT_MAX_BYTES


def _png(width: int = 4, height: int = 3, pad: int = 0) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (width, height), (10, 20, 30)).save(buf, format="PNG")
    data = buf.getvalue()
    if pad:  # an ancillary chunk before IEND makes a large but well-formed PNG
        chunk = b"tEXt" + b"x" * pad
        extra = struct.pack(">I", pad) + chunk + struct.pack(">I", zlib.crc32(chunk))
        data = data[:-12] + extra + data[-12:]
    return data


def _tuned_campaign(dash: Any, robots: int = 3) -> int:
    r = dash.client.post(
        "/api/v1/campaigns", json=campaign_body(wafer_capacity=3, trials_per_robot=3), headers=dash.h()
    )
    cid = r.json()["id"]
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan)
    for _ in range(robots):
        worker.tune(cid, 3)
    return cid


def test_a_gait_is_uploaded_by_staff_or_the_robots_claim_holder(dash: Any) -> None:
    """Issue 14 item 8: a worker token may attach a gait only to a robot whose claim it holds (or completed)."""
    cid = _tuned_campaign(dash, robots=1)
    robots = wafers_of(dash.client, cid, dash.tokens["staff"])[0]["robots"]
    tuned = next(r["id"] for r in robots if r["status"] == "done")
    untouched = next(r["id"] for r in robots if r["status"] == "ready")
    made = dash.client.post(
        "/api/v1/tokens", json={"role": "worker", "name": "rig-9"}, headers=dash.h("admin")
    )
    other = made.json()["token"]
    for robot, token in ((tuned, other), (untouched, dash.tokens["worker"])):
        r = dash.client.put(
            f"/api/v1/robots/{robot}/gait", json=gait_body(), headers={"Authorization": f"Bearer {token}"}
        )
        assert r.status_code == 403 and r.json()["code"] == "not_claim_owner", r.text
        assert dash.client.get(f"/api/v1/robots/{robot}/gait", headers=dash.h()).status_code == 404
    assert (
        dash.client.put(
            f"/api/v1/robots/{tuned}/gait", json=gait_body(), headers=dash.h("worker")
        ).status_code
        == 200
    )
    assert (
        dash.client.put(f"/api/v1/robots/{untouched}/gait", json=gait_body(), headers=dash.h()).status_code
        == 200
    )


def test_image_size_checks_signature_header_and_trailer() -> None:
    assert image_size(_png(7, 5), "image/png") == (7, 5)
    gif = gait_gif(frames=2, size=(30, 20))
    assert image_size(gif, "image/gif") == (30, 20)
    with pytest.raises(GaitInvalid, match="not a PNG"):
        image_size(gif, "image/png")
    with pytest.raises(GaitInvalid, match="not a GIF"):
        image_size(_png(), "image/gif")
    with pytest.raises(GaitInvalid, match="truncated"):
        image_size(_png()[:-5], "image/png")
    with pytest.raises(GaitInvalid, match="truncated"):
        image_size(gif[:-1], "image/gif")
    with pytest.raises(GaitInvalid, match="each side"):
        image_size(_png(4000, 2), "image/png")


def test_a_worker_posts_a_gait_and_the_page_shows_the_best_robots(dash: Any) -> None:
    cid = _tuned_campaign(dash)
    best = dash.client.get(f"/api/v1/campaigns/{cid}", headers=dash.h()).json()["best"]["robot_id"]
    gif = gait_gif()
    r = dash.client.put(f"/api/v1/robots/{best}/gait", json=gait_body(gif), headers=dash.h("worker"))
    assert r.status_code == 200, r.text
    meta = r.json()
    assert (
        meta["media_type"] == "image/gif"
        and meta["size_bytes"] == len(gif)
        and meta["uploaded_by"] == "worker:worker"
    )
    r = dash.client.get(f"/api/v1/robots/{best}/gait", headers=dash.h("staff"))
    assert r.status_code == 200 and r.content == gif and r.headers["content-type"] == "image/gif"
    assert (
        r.headers["x-content-type-options"] == "nosniff" and "sandbox" in r.headers["content-security-policy"]
    )
    assert (
        dash.client.get(
            f"/api/v1/robots/{best}/gait", headers={**dash.h(), "If-None-Match": r.headers["etag"]}
        ).status_code
        == 304
    )

    sign_in(dash.client, dash.tokens["staff"])
    data = dash.client.get(f"/dashboard/api/campaigns/{cid}/data").json()
    assert data["gait"]["robot_id"] == best and data["gait"]["url"].startswith(
        f"/dashboard/robots/{best}/gait?v="
    )
    img = dash.client.get(data["gait"]["url"])
    assert img.status_code == 200 and img.content == gif
    events = dash.client.get(f"/api/v1/campaigns/{cid}/export?format=csv&level=events", headers=dash.h()).text
    assert "gait_uploaded" in events

    # Replacing it keeps one image per robot; deleting is for staff.
    png = _png()
    assert (
        dash.client.put(
            f"/api/v1/robots/{best}/gait", json=gait_body(png, "image/png"), headers=dash.h()
        ).status_code
        == 200
    )
    assert dash.client.get(f"/api/v1/robots/{best}/gait", headers=dash.h()).content == png
    assert dash.client.delete(f"/api/v1/robots/{best}/gait", headers=dash.h("worker")).status_code == 403
    assert dash.client.delete(f"/api/v1/robots/{best}/gait", headers=dash.h()).status_code == 204
    r = dash.client.get(f"/api/v1/robots/{best}/gait", headers=dash.h())
    assert r.status_code == 404 and r.json()["code"] == "gait_not_found"
    data = dash.client.get(f"/dashboard/api/campaigns/{cid}/data").json()
    assert data["gait"] == {"robot_id": best, "url": None}  # the page shows its placeholder


@pytest.mark.parametrize(
    ("body", "code"),
    [
        ({"media_type": "image/gif", "data_base64": "!!!not base64!!!"}, "gait_invalid"),
        (
            {"media_type": "image/png", "data_base64": base64.b64encode(b"GIF89a" + b"\0" * 20).decode()},
            "gait_invalid",
        ),
        (
            {"media_type": "image/svg+xml", "data_base64": base64.b64encode(b"<svg/>" * 4).decode()},
            "literal_error",
        ),
        (
            {"media_type": "image/png", "data_base64": base64.b64encode(_png(pad=GAIT_MAX_BYTES)).decode()},
            "string_too_long",
        ),
        (
            {
                "media_type": "image/png",
                "data_base64": base64.b64encode(_png(pad=GAIT_MAX_BYTES - 200)).decode()[:-4] + "====",
            },
            "gait_invalid",
        ),
    ],
)
def test_bad_gait_uploads_are_refused_and_nothing_is_stored(
    dash: Any, body: dict[str, str], code: str
) -> None:
    cid = _tuned_campaign(dash, robots=1)
    robot = wafers_of(dash.client, cid, dash.tokens["staff"])[0]["robots"][0]["id"]
    r = dash.client.put(f"/api/v1/robots/{robot}/gait", json=body, headers=dash.h("worker"))
    assert r.status_code in (413, 422) and r.json()["code"] == code, r.text
    assert dash.client.get(f"/api/v1/robots/{robot}/gait", headers=dash.h()).status_code == 404


def test_a_gait_at_the_cap_is_accepted_and_one_byte_more_is_not(dash: Any) -> None:
    cid = _tuned_campaign(dash, robots=1)
    robot = wafers_of(dash.client, cid, dash.tokens["staff"])[0]["robots"][0]["id"]
    base = len(_png())
    exact = _png(pad=GAIT_MAX_BYTES - base - 12)
    assert len(exact) == GAIT_MAX_BYTES
    r = dash.client.put(f"/api/v1/robots/{robot}/gait", json=gait_body(exact, "image/png"), headers=dash.h())
    assert r.status_code == 200, r.text
    over = _png(pad=GAIT_MAX_BYTES - base - 11)
    r = dash.client.put(f"/api/v1/robots/{robot}/gait", json=gait_body(over, "image/png"), headers=dash.h())
    assert r.status_code == 422 and "cap" in r.json()["message"]
    assert (
        dash.client.put("/api/v1/robots/999999/gait", json=gait_body(), headers=dash.h()).status_code == 404
    )


def test_cross_evaluation_round_trip_and_checks(dash: Any) -> None:
    cid = _tuned_campaign(dash)
    other = _tuned_campaign(dash, robots=1)
    ids = [r["id"] for r in wafers_of(dash.client, cid, dash.tokens["staff"])[0]["robots"]]
    url = f"/api/v1/campaigns/{cid}/cross-evaluation"
    r = dash.client.get(url, headers=dash.h())
    assert r.status_code == 404 and r.json()["code"] == "cross_evaluation_not_found"
    sign_in(dash.client, dash.tokens["staff"])
    assert dash.client.get(f"/dashboard/api/campaigns/{cid}/data").json()["cross_evaluation"] is None

    rewards = [[2.0, 1.0, 3.0], [1.0, 4.0, 1.5], [-1.0, 2.0, 1.5]]
    body = {"robot_ids": ids, "rewards": rewards, "notes": "3 seeds"}
    r = dash.client.put(url, json=body, headers=dash.h("worker"))
    assert r.status_code == 403 and r.json()["code"] == "forbidden"  # Table I is the staff's
    assert dash.client.get(url, headers=dash.h()).status_code == 404  # nothing stored
    r = dash.client.put(url, json=body, headers=dash.h("staff"))
    assert r.status_code == 200, r.text
    pct = r.json()["relative_pct"]
    assert pct[0][0] == 0.0 and pct[1][0] == pytest.approx(-50.0) and pct[0][2] == pytest.approx(100.0)
    assert pct[2][0] == pytest.approx(-150.0)
    assert dash.client.get(url, headers=dash.h()).json()["rewards"] == rewards
    data = dash.client.get(f"/dashboard/api/campaigns/{cid}/data").json()["cross_evaluation"]
    assert data["robot_ids"] == ids and len(data["labels"]) == 3 and data["notes"] == "3 seeds"

    foreign = wafers_of(dash.client, other, dash.tokens["staff"])[0]["robots"][0]["id"]
    bad = [
        ({"robot_ids": ids, "rewards": [[1.0, 2.0], [3.0, 4.0]]}, "cross_evaluation_invalid"),
        ({"robot_ids": [ids[0], foreign], "rewards": [[1.0, 2.0], [3.0, 4.0]]}, "cross_evaluation_invalid"),
        ({"robot_ids": [ids[0], ids[0]], "rewards": [[1.0, 2.0], [3.0, 4.0]]}, "value_error"),
    ]
    for body, code in bad:
        r = dash.client.put(url, json=body, headers=dash.h())
        assert r.status_code == 422 and r.json()["code"] == code, (body, r.text)
    raw = f'{{"robot_ids": [{ids[0]}, {ids[1]}], "rewards": [[1.0, NaN], [3.0, 4.0]]}}'
    r = dash.client.put(url, content=raw, headers={**dash.h(), "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["code"] == "finite_number", r.text
    assert dash.client.get(url, headers=dash.h()).json()["rewards"] == rewards  # unchanged


def test_relative_pct_is_the_papers_table_one_figure() -> None:
    out = relative_pct([[4.0, 1.0], [2.0, 0.0]])
    assert out[0] == [0.0, None] and out[1] == [-50.0, None]
