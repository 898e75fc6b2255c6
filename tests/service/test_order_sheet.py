"""A fab-ready order sheet (issue 12, item 6), on SQLite and PostgreSQL.

A wafer's sheet prints, per slot, its label, each ratio with 6 significant digits and its absolute
dimension, ratio x the campaign's nominal size, rounded to the campaign's fabrication precision; with the
campaign's name, the wafer index, the PO recorded at the order, the dates; as CSV, JSON and a printable
HTML page, named after the campaign and the wafer index. Bad fabrication settings, an overlong PO and an
unknown format are refused with a message, and nothing is written.
"""

from __future__ import annotations

import csv
import io
import re
from decimal import Decimal
from html.parser import HTMLParser
from typing import Any

import pytest
from service_helpers import Api, db_session, small_campaign
from sqlalchemy import func, select

from service.models import Campaign, Event, Wafer
from service.order_sheet import absolute_mm, file_name, ratio_text, slug

NOMINAL = {"leg_scale_front": 4.2, "leg_scale_mid": 4.0, "leg_scale_rear": 3.3}
DAY = re.compile(r"^\d{4}-\d{2}-\d{2}$")


def _counts(api: Api) -> dict[str, Any]:
    """What a refused request must leave as it was: row counts and every wafer's status and PO."""
    with db_session(api) as s:
        return {
            "campaigns": s.scalar(select(func.count()).select_from(Campaign)),
            "events": s.scalar(select(func.count()).select_from(Event)),
            "wafers": sorted(tuple(row) for row in s.execute(select(Wafer.id, Wafer.status, Wafer.po))),
        }


def _campaign(api: Api, **overrides: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """A staff-fabricated campaign and its wafer 0 (proposed)."""
    r = api.post("/api/v1/campaigns", small_campaign(**{"auto_fabricate": False} | overrides))
    assert r.status_code == 201, r.text
    campaign = r.json()
    wafer = api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"][0]
    return campaign, wafer


def _sheet(api: Api, wafer_id: int, fmt: str) -> Any:
    r = api.get(f"/api/v1/wafers/{wafer_id}/order-sheet", params={"format": fmt})
    assert r.status_code == 200, r.text
    return r


def _csv(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


class _Page(HTMLParser):
    """The text of every table row of a page, and the tags it holds."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self.tags: set[str] = set()
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.add(tag)
        if tag == "tr":
            self.rows.append([])
        if tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


# ----------------------------------------------------------------------------- the figures


@pytest.mark.parametrize(
    ("ratio", "nominal", "precision", "expected"),
    [
        (1.2345, 3.7, "0.01", "4.57"),  # 4.56765
        (0.7, 3.7, "0.01", "2.59"),
        (1.0, 4.005, "0.01", "4.01"),  # a tie rounds half up
        (1.0, 4.0, "0.005", "4.000"),
        (1.1, 3.3, "0.005", "3.630"),  # 3.63 (a float product would be 3.6300000000000003)
        (1.4, 3.7, "0.0001", "5.1800"),
        (0.93, 3.7, "1", "3"),
    ],
)
def test_absolute_dimension_is_ratio_times_nominal_rounded(
    ratio: float, nominal: float, precision: str, expected: str
) -> None:
    assert str(absolute_mm(ratio, nominal, Decimal(precision))) == expected


def test_ratio_text_and_file_names() -> None:
    assert ratio_text(0.900318413414061) == "0.900318"
    assert ratio_text(1.0) == "1.00000"
    assert ratio_text(1.3619872697629034) == "1.36199"
    assert slug("Hexa 2 / légs (v3)") == "hexa-2-l-gs-v3"
    assert slug("<<>>") == "campaign"
    assert file_name("hexa-2", 1, "csv") == "hexa-2_wafer1_order.csv"


def test_sheet_figures_follow_the_campaign_settings(api: Api) -> None:
    campaign, wafer = _campaign(api, nominal_dimensions_mm=NOMINAL, fabrication_precision_mm=0.005)
    assert campaign["nominal_dimensions_mm"] == NOMINAL and campaign["fabrication_precision_mm"] == 0.005
    doc = _sheet(api, wafer["id"], "json").json()
    rows = _csv(_sheet(api, wafer["id"], "csv").text)
    assert doc["fabrication_precision_mm"] == 0.005 and len(doc["slots"]) == len(rows) == 3
    for robot, slot, row in zip(wafer["robots"], doc["slots"], rows, strict=True):
        assert slot["slot"] == robot["slot"] == int(row["slot"])
        for name, ratio in zip(NOMINAL, robot["morphology"], strict=True):
            exact = ratio * NOMINAL[name]
            mm = slot["dimensions_mm"][name]
            assert abs(mm - exact) <= 0.0025 + 1e-9  # the nearest multiple of the precision
            assert abs(mm / 0.005 - round(mm / 0.005)) < 1e-6
            assert row[f"{name} [mm]"] == f"{mm:.3f}"  # printed with the precision's decimals
            assert row[f"{name} [ratio]"] == ratio_text(ratio)
            assert len(re.sub(r"^0\.0*|\.", "", ratio_text(ratio))) == 6  # significant digits
            assert slot["values"][name] == pytest.approx(ratio, rel=1e-5)
        assert row["fabrication_precision_mm"] == "0.005"


def test_default_settings_are_the_paper_robot(api: Api) -> None:
    campaign, wafer = _campaign(api)
    assert campaign["nominal_dimensions_mm"] == dict.fromkeys(NOMINAL, 3.7)
    assert campaign["fabrication_precision_mm"] == 0.01
    rows = _csv(_sheet(api, wafer["id"], "csv").text)
    for robot, row in zip(wafer["robots"], rows, strict=True):
        front = Decimal(repr(robot["morphology"][0])) * Decimal("3.7")
        assert row["leg_scale_front [mm]"] == str(front.quantize(Decimal("0.01"), rounding="ROUND_HALF_UP"))
    # a custom space's parameter has no nominal size unless given one: its value only
    space = [{"name": "body_scale", "low": 0.5, "high": 2.0, "unit": "ratio"}]
    campaign, wafer = _campaign(api, name="custom", morphology_space=space)
    assert campaign["nominal_dimensions_mm"] == {}
    (row, *_) = _csv(_sheet(api, wafer["id"], "csv").text)
    assert "body_scale [ratio]" in row and "body_scale [mm]" not in row


# ----------------------------------------------------------------------------- names, PO, dates, formats


def test_every_format_names_the_campaign_wafer_po_and_dates(api: Api) -> None:
    _campaign_doc, wafer = _campaign(api, name="Hexa-2")
    before = _sheet(api, wafer["id"], "json").json()
    assert before["po"] == "" and before["ordered_on"] is None and DAY.match(before["proposed_on"])
    assert "not yet ordered" in _sheet(api, wafer["id"], "html").text
    r = api.post(f"/api/v1/wafers/{wafer['id']}/order", {"po": "PO-4711", "notes": "fab run 17"})
    assert r.status_code == 200 and r.json()["po"] == "PO-4711", r.text
    assert api.get(f"/api/v1/wafers/{wafer['id']}").json()["po"] == "PO-4711"

    r = _sheet(api, wafer["id"], "csv")
    assert r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"] == 'attachment; filename="hexa-2_wafer0_order.csv"'
    rows = _csv(r.text)
    assert list(rows[0])[:5] == ["slot_label", "campaign", "wafer_index", "slot", "status"]
    assert list(rows[0])[-1] == "robot_id"  # the database id only as a trailing reference
    for robot, row in zip(wafer["robots"], rows, strict=True):
        assert row["slot_label"] == f"Hexa-2-W0-S{robot['slot']}"
        assert (row["campaign"], row["wafer_index"], row["po"]) == ("Hexa-2", "0", "PO-4711")
        assert row["status"] == "awaiting_fabrication" and int(row["robot_id"]) == robot["id"]
        assert DAY.match(row["ordered_on"]) and DAY.match(row["proposed_on"])
        assert row["generated_at"].endswith("Z")

    r = _sheet(api, wafer["id"], "json")
    assert r.headers["content-disposition"] == 'attachment; filename="hexa-2_wafer0_order.json"'
    doc = r.json()
    assert (doc["campaign"], doc["wafer_index"], doc["po"], doc["notes"]) == (
        "Hexa-2",
        0,
        "PO-4711",
        "fab run 17",
    )
    assert doc["ordered_on"] == rows[0]["ordered_on"] and doc["wafer_status"] == "ordered"
    assert [s["label"] for s in doc["slots"]] == [r["slot_label"] for r in rows]
    assert [p["nominal_mm"] for p in doc["parameters"]] == [3.7, 3.7, 3.7]

    r = _sheet(api, wafer["id"], "html")
    assert r.headers["content-type"].startswith("text/html")
    assert r.headers["content-disposition"] == 'inline; filename="hexa-2_wafer0_order.html"'
    csp = r.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "'sha256-" in csp and "unsafe-inline" not in csp
    assert "script-src" not in csp  # default-src 'none' forbids every script
    page = _Page()
    page.feed(r.text)
    assert "script" not in page.tags and "style" in page.tags
    body = [row for row in page.rows if row and row[0].startswith("Hexa-2-W0-S")]
    assert [row[0] for row in body] == [row["slot_label"] for row in rows]
    for cells, row in zip(body, rows, strict=True):
        assert cells[3:5] == [row["leg_scale_front [ratio]"], row["leg_scale_front [mm]"]]
    assert "PO-4711" in r.text and "Ordered on" in r.text and "0.01 mm" in r.text


def test_hostile_names_are_escaped_and_defused(api: Api) -> None:
    name = '=HYPERLINK("x")<script>alert(1)</script>&"'
    _campaign_doc, wafer = _campaign(api, name=name)
    r = api.post(f"/api/v1/wafers/{wafer['id']}/order", {"po": "<img src=x onerror=alert(1)>"})
    assert r.status_code == 200, r.text
    page = _sheet(api, wafer["id"], "html")
    assert "<script>" not in page.text and "<img" not in page.text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;&amp;&quot;" in page.text
    assert "&lt;img src=x onerror=alert(1)&gt;" in page.text
    parsed = _Page()
    parsed.feed(page.text)
    assert parsed.tags.isdisjoint({"script", "img"})
    disposition = page.headers["content-disposition"]
    assert re.fullmatch(r'inline; filename="[a-z0-9-]+_wafer0_order\.html"', disposition), disposition
    rows = _csv(_sheet(api, wafer["id"], "csv").text)
    assert rows[0]["campaign"] == "'" + name and rows[0]["slot_label"].startswith("'=HYPERLINK")
    assert _sheet(api, wafer["id"], "json").json()["campaign"] == name


# ----------------------------------------------------------------------------- bad input


def test_unknown_format_or_wafer_is_refused(api: Api) -> None:
    _campaign_doc, wafer = _campaign(api)
    r = api.get(f"/api/v1/wafers/{wafer['id']}/order-sheet", params={"format": "xlsx"})
    assert r.status_code == 422 and "'csv', 'json' or 'html'" in r.json()["message"], r.text
    r = api.get("/api/v1/wafers/999999/order-sheet", params={"format": "html"})
    assert r.status_code == 404 and "wafer 999999 does not exist" in r.json()["message"], r.text


@pytest.mark.parametrize(
    ("settings", "said"),
    [
        ({"nominal_dimensions_mm": {"leg_scale_front": 0}}, "greater than 0"),
        ({"nominal_dimensions_mm": {"leg_scale_front": -3.7}}, "greater than 0"),
        ({"nominal_dimensions_mm": {"leg_scale_front": 1e6}}, "less than or equal to 10000"),
        ({"nominal_dimensions_mm": {"leg_scale_front": "3.7"}}, "must be a JSON number"),
        ({"nominal_dimensions_mm": {"leg_scale_front": None}}, "must be a JSON number"),
        ({"nominal_dimensions_mm": {"leg_length": 3.7}}, "'leg_length', which is not a morphology"),
        ({"nominal_dimensions_mm": {"cpg_freq": 3.7}}, "'cpg_freq', which is not a morphology"),
        ({"nominal_dimensions_mm": ["leg_scale_front"]}, "valid dictionary"),
        ({"fabrication_precision_mm": 0}, "greater than or equal to 0.0001"),
        ({"fabrication_precision_mm": -0.01}, "greater than or equal to 0.0001"),
        ({"fabrication_precision_mm": 5.0}, "less than or equal to 1"),
        ({"fabrication_precision_mm": 0.00015}, "multiple of 0.0001 mm"),
        ({"fabrication_precision_mm": "0.01"}, "must be a JSON number"),
        (
            {
                "morphology_space": [{"name": "width", "low": 1.0, "high": 2.0, "unit": "mm"}],
                "nominal_dimensions_mm": {"width": 3.0},
            },
            "is in 'mm', not a ratio",
        ),
        (
            {
                "morphology_space": [{"name": "tilt", "low": -1.0, "high": 1.0, "unit": "ratio"}],
                "nominal_dimensions_mm": {"tilt": 3.0},
            },
            "a length ratio must be positive",
        ),
    ],
)
def test_bad_fabrication_settings_are_refused(api: Api, settings: dict[str, Any], said: str) -> None:
    before = _counts(api)
    r = api.post("/api/v1/campaigns", small_campaign(auto_fabricate=False, **settings))
    assert r.status_code == 422, r.text
    assert said in r.json()["message"], r.json()["message"]
    assert _counts(api) == before


@pytest.mark.parametrize(
    ("po", "said"),
    [("P" * 65, "at most 64 characters"), ("PO\n4711", "should match pattern"), (4711, "valid string")],
)
def test_bad_po_is_refused_and_the_wafer_stays_proposed(api: Api, po: Any, said: str) -> None:
    _campaign_doc, wafer = _campaign(api)
    before = _counts(api)
    r = api.post(f"/api/v1/wafers/{wafer['id']}/order", {"po": po})
    assert r.status_code == 422 and r.json()["message"].startswith("body.po:"), r.text
    assert said in r.json()["message"], r.json()["message"]
    assert _counts(api) == before
    assert api.get(f"/api/v1/wafers/{wafer['id']}").json()["status"] == "proposed"


def test_the_order_event_records_the_po(api: Api) -> None:
    campaign, wafer = _campaign(api)
    assert api.post(f"/api/v1/wafers/{wafer['id']}/order", {"po": "PO-1"}).status_code == 200
    with db_session(api) as s:
        event = s.scalars(
            select(Event).where(Event.campaign_id == campaign["id"], Event.kind == "wafer_ordered")
        ).one()
        assert event.data["po"] == "PO-1"


# ----------------------------------------------------------------------------- export and import


def test_export_and_import_keep_the_settings_and_the_po(api: Api) -> None:
    campaign, wafer = _campaign(api, nominal_dimensions_mm=NOMINAL, fabrication_precision_mm=0.02)
    assert api.post(f"/api/v1/wafers/{wafer['id']}/order", {"po": "PO-9"}).status_code == 200
    doc = api.get(f"/api/v1/campaigns/{campaign['id']}/export").json()
    assert doc["campaign"]["nominal_dimensions_mm"] == NOMINAL and doc["wafers"][0]["po"] == "PO-9"
    wafers_csv = api.get(f"/api/v1/campaigns/{campaign['id']}/export?format=csv&level=wafers").text
    assert _csv(wafers_csv)[0]["po"] == "PO-9"
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 201, r.text
    imported = r.json()
    assert imported["nominal_dimensions_mm"] == NOMINAL and imported["fabrication_precision_mm"] == 0.02
    (copy,) = api.get(f"/api/v1/campaigns/{imported['id']}/wafers").json()["items"]
    assert copy["po"] == "PO-9"

    def slots(wafer_id: int) -> list[dict[str, Any]]:
        return [s | {"robot_id": None} for s in _sheet(api, wafer_id, "json").json()["slots"]]

    assert slots(copy["id"]) == slots(wafer["id"])  # the same sheet but for the robots' ids

    # an export made before fabrication settings and POs: the defaults of its space, no PO
    del doc["campaign"]["nominal_dimensions_mm"], doc["campaign"]["fabrication_precision_mm"]
    for w in doc["wafers"]:
        del w["po"]
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 201, r.text
    assert r.json()["nominal_dimensions_mm"] == dict.fromkeys(NOMINAL, 3.7)
    assert r.json()["fabrication_precision_mm"] == 0.01

    # a document with bad settings is refused whole
    before = _counts(api)
    doc["campaign"]["nominal_dimensions_mm"] = {"leg_scale_front": -1.0}
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 422 and "greater than 0" in r.json()["message"], r.text
    doc["campaign"]["nominal_dimensions_mm"] = {"nope": 1.0}
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 422 and "'nope', which is not a morphology" in r.json()["message"], r.text
    assert _counts(api) == before
