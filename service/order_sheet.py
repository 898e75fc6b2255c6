"""The order sheet of a wafer: what the fab builds, slot by slot, under the lab's names.

**What a morphology value means physically.** Each parameter of a campaign's morphology space is a
dimensionless scale: the length of one part of the robot divided by that part's nominal length (in the
paper, the length of a leg pair over the nominal leg, docs/algorithm.md §1). A fab lays out lengths, not
ratios, so the sheet prints, per parameter, the absolute dimension ``ratio x nominal`` in mm. The nominal
size is the campaign's, per parameter (``nominal_dimensions_mm``), since the parts a space scales need
not share one reference length (a custom space may scale a leg and a body segment); one body length for
all would force them to. By default a campaign on the paper's space gets the paper microrobot's leg,
3.7 mm for each leg pair (the authors' scene is 100 times the microrobot, with 0.37 m legs,
docs/algorithm.md §7). A parameter without a nominal size (a custom one, or one not in a ratio) is
printed in its own unit only.

**Rounding.** The absolute dimension is rounded (half up) to the campaign's fabrication precision
(``fabrication_precision_mm``, 0.01 mm by default): what the fab can realise, printed with exactly the
precision's decimals. The model keeps the exact ratio; the part built differs from it by at most half
the precision. Ratios are printed with :data:`RATIO_DIGITS` significant digits: a millionth of the
nominal is far below any fab's precision (0.01 mm of a 3.7 mm leg is 0.3 %) and above float noise.

**Names.** A wafer is its campaign's name and its index, a slot its label ``<campaign>-W<index>-S<slot>``
(what is written on the part); the database ids are trailing references only (the JSON's ``campaign_id``
and ``wafer_id``, a ``robot_id`` per slot). The sheet comes as CSV (one row per slot, each carrying the
wafer's facts; cells a spreadsheet would run are defused, ``service.spreadsheet``), JSON, or a printable
HTML page: self-contained, its one inline style allowed by hash in its own Content-Security-Policy, no
script, every value escaped (campaign names, POs and notes are typed by people).
"""

from __future__ import annotations

import base64
import csv
import hashlib
import html
import io
import json
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from decimal import ROUND_HALF_UP, Decimal
from typing import Any, Final, Literal

from sqlalchemy.orm import Session

from service import repository
from service.errors import InvalidInput
from service.models import Campaign, Wafer
from service.spreadsheet import cell

#: The formats of an order sheet.
SheetFormat = Literal["csv", "json", "html"]
FORMATS: Final = ("csv", "json", "html")
#: Significant digits of a printed ratio.
RATIO_DIGITS: Final = 6
SHEET_FORMAT: Final = "fabloop-order-sheet"
SHEET_VERSION: Final = 1


@dataclass(frozen=True)
class Parameter:
    """One morphology parameter of the sheet, with its nominal size (mm) if it has one."""

    name: str
    unit: str
    low: float
    high: float
    nominal_mm: float | None


@dataclass(frozen=True)
class SlotLine:
    """One slot: its label, status, value per parameter and absolute dimension (mm) where there is one."""

    label: str
    slot: int
    status: str
    values: tuple[float, ...]
    dimensions_mm: tuple[Decimal | None, ...]
    robot_id: int


@dataclass(frozen=True)
class OrderSheet:
    """The facts of a wafer's order sheet, before any format."""

    campaign: str
    wafer_index: int
    wafer_status: str
    po: str
    notes: str
    proposed_at: datetime
    ordered_at: datetime | None
    generated_at: datetime
    precision_mm: Decimal
    parameters: tuple[Parameter, ...]
    slots: tuple[SlotLine, ...]
    campaign_id: int
    wafer_id: int


@dataclass(frozen=True)
class SheetFile:
    """An order sheet ready to send: body, media type, file name and response headers."""

    body: str
    media_type: str
    filename: str
    headers: dict[str, str]


# ----------------------------------------------------------------------------- figures and names


def absolute_mm(ratio: float, nominal_mm: float, precision_mm: Decimal) -> Decimal:
    """``ratio x nominal_mm`` rounded half up to a multiple of ``precision_mm`` (with its decimals)."""
    exact = Decimal(repr(float(ratio))) * Decimal(repr(float(nominal_mm)))
    return (exact / precision_mm).quantize(Decimal(1), rounding=ROUND_HALF_UP) * precision_mm


def ratio_text(value: float) -> str:
    """A value with :data:`RATIO_DIGITS` significant digits, trailing zeros kept (``1.00000``)."""
    return f"{float(value):#.{RATIO_DIGITS}g}".rstrip(".")


def slot_label(campaign: str, wafer_index: int, slot: int) -> str:
    """The label of a part: ``<campaign>-W<index>-S<slot>``."""
    return f"{campaign}-W{wafer_index}-S{slot}"


def slug(name: str) -> str:
    """``name`` as a file-name part: lower-case ASCII letters, digits and single dashes (``campaign``
    if nothing is left)."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")[:60].strip("-") or "campaign"


def file_name(campaign: str, wafer_index: int, fmt: str) -> str:
    """The sheet's file name, e.g. ``hexa-2_wafer1_order.csv``."""
    return f"{slug(campaign)}_wafer{wafer_index}_order.{fmt}"


def _precision(value: float) -> Decimal:
    return Decimal(repr(float(value))).normalize()


def _utc(at: datetime) -> str:
    return at.astimezone(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def _day(at: datetime | None) -> str:
    return "" if at is None else at.astimezone(UTC).date().isoformat()


# ----------------------------------------------------------------------------- the sheet


def build_order_sheet(session: Session, wafer_id: int, now: datetime) -> OrderSheet:
    """The order sheet of a wafer, generated at ``now``.

    Raises:
        WaferNotFound: if there is no such wafer.
    """
    wafer = repository.get(session, Wafer, wafer_id)
    campaign = repository.get(session, Campaign, wafer.campaign_id)
    robots = repository.robots_of_wafers(session, [wafer.id])[wafer.id]
    nominal = campaign.nominal_dimensions_mm or {}
    precision = _precision(campaign.fabrication_precision_mm)
    params = tuple(
        Parameter(p["name"], p.get("unit", ""), p["low"], p["high"], nominal.get(p["name"]))
        for p in campaign.morphology_space
    )
    slots = tuple(
        SlotLine(
            label=slot_label(campaign.name, wafer.index, r.slot),
            slot=r.slot,
            status=r.status,
            values=tuple(float(v) for v in r.morphology),
            dimensions_mm=tuple(
                None if p.nominal_mm is None else absolute_mm(v, p.nominal_mm, precision)
                for p, v in zip(params, r.morphology, strict=True)
            ),
            robot_id=r.id,
        )
        for r in robots
    )
    return OrderSheet(
        campaign=campaign.name,
        wafer_index=wafer.index,
        wafer_status=wafer.status,
        po=wafer.po,
        notes=wafer.notes,
        proposed_at=wafer.proposed_at,
        ordered_at=wafer.ordered_at,
        generated_at=now,
        precision_mm=precision,
        parameters=params,
        slots=slots,
        campaign_id=campaign.id,
        wafer_id=wafer.id,
    )


def render_order_sheet(session: Session, wafer_id: int, fmt: str, now: datetime) -> SheetFile:
    """The order sheet of a wafer as a CSV, JSON or HTML file.

    Raises:
        WaferNotFound, InvalidInput: no such wafer; a format other than csv, json or html.
    """
    if fmt not in FORMATS:
        raise InvalidInput(f"format must be csv, json or html, got {fmt!r}", code="invalid_format")
    sheet = build_order_sheet(session, wafer_id, now)
    name = file_name(sheet.campaign, sheet.wafer_index, fmt)
    if fmt == "html":
        headers = {"Content-Disposition": f'inline; filename="{name}"', **HTML_HEADERS}
        return SheetFile(to_html(sheet), "text/html; charset=utf-8", name, headers)
    headers = {"Content-Disposition": f'attachment; filename="{name}"'}
    if fmt == "json":
        return SheetFile(json.dumps(to_json(sheet), indent=2), "application/json", name, headers)
    return SheetFile(to_csv(sheet), "text/csv", name, headers)


def column_titles(p: Parameter) -> list[str]:
    """The sheet's columns of a parameter: its value (with its unit) and, with a nominal size, mm."""
    titles = [f"{p.name} [{p.unit}]" if p.unit else p.name]
    return titles + ([f"{p.name} [mm]"] if p.nominal_mm is not None else [])


def to_csv(sheet: OrderSheet) -> str:
    """One row per slot; each row carries the wafer's facts, the database robot id last."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header = ["slot_label", "campaign", "wafer_index", "slot", "status"]
    header += [t for p in sheet.parameters for t in column_titles(p)]
    header += ["po", "ordered_on", "proposed_on", "generated_at", "fabrication_precision_mm", "robot_id"]
    writer.writerow([cell(h) for h in header])
    for s in sheet.slots:
        figures: list[str] = []
        for p, v, mm in zip(sheet.parameters, s.values, s.dimensions_mm, strict=True):
            figures.append(ratio_text(v))
            if p.nominal_mm is not None:
                figures.append(str(mm))
        facts = [_day(sheet.ordered_at), _day(sheet.proposed_at), _utc(sheet.generated_at)]
        first = [cell(s.label), cell(sheet.campaign), sheet.wafer_index, s.slot, s.status]
        writer.writerow([*first, *figures, cell(sheet.po), *facts, str(sheet.precision_mm), s.robot_id])
    return buf.getvalue()


def to_json(sheet: OrderSheet) -> dict[str, Any]:
    """The sheet as a JSON document (numbers rounded as printed; ids as trailing references)."""
    return {
        "format": SHEET_FORMAT,
        "version": SHEET_VERSION,
        "campaign": sheet.campaign,
        "wafer_index": sheet.wafer_index,
        "wafer_status": sheet.wafer_status,
        "po": sheet.po,
        "ordered_on": _day(sheet.ordered_at) or None,
        "proposed_on": _day(sheet.proposed_at),
        "generated_at": _utc(sheet.generated_at),
        "fabrication_precision_mm": float(sheet.precision_mm),
        "notes": sheet.notes,
        "parameters": [
            {"name": p.name, "unit": p.unit, "low": p.low, "high": p.high, "nominal_mm": p.nominal_mm}
            for p in sheet.parameters
        ],
        "slots": [
            {
                "label": s.label,
                "slot": s.slot,
                "status": s.status,
                "values": {p.name: float(ratio_text(v)) for p, v in zip(sheet.parameters, s.values)},
                "dimensions_mm": {
                    p.name: float(mm) for p, mm in zip(sheet.parameters, s.dimensions_mm) if mm is not None
                },
                "robot_id": s.robot_id,
            }
            for s in sheet.slots
        ],
        "campaign_id": sheet.campaign_id,
        "wafer_id": sheet.wafer_id,
    }


# ----------------------------------------------------------------------------- the printable page

#: The page's style: A4 portrait, the table fits the width, nothing but the sheet printed.
CSS: Final = """
@page { size: A4; margin: 14mm; }
* { box-sizing: border-box; }
body { font: 11pt/1.35 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: #111; margin: 0; }
main { max-width: 190mm; margin: 0 auto; padding: 8mm 0; }
h1 { font-size: 17pt; margin: 0 0 1mm; }
.sub { margin: 0 0 4mm; color: #444; }
dl { display: grid; grid-template-columns: max-content 1fr; gap: 1mm 6mm; margin: 0 0 5mm; }
dt { color: #444; }
dd { margin: 0; font-weight: 600; overflow-wrap: anywhere; }
table { width: 100%; border-collapse: collapse; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #888; padding: 1.2mm 2mm; text-align: right; }
th { background: #eee; font-weight: 600; }
td.label, th.label, td.status { text-align: left; overflow-wrap: anywhere; }
td.mm { font-weight: 700; }
.unit { font-weight: 400; color: #444; }
.note { font-size: 9.5pt; color: #333; margin: 3mm 0; }
.notes { white-space: pre-wrap; border-left: 2px solid #888; padding-left: 3mm; }
.sign { display: grid; grid-template-columns: repeat(3, 1fr); gap: 8mm; margin-top: 14mm; }
.sign span { border-top: 1px solid #111; padding-top: 1mm; font-size: 9.5pt; }
@media print { main { padding: 0; } th { background: #eee !important; print-color-adjust: exact; } }
"""


def style_hash(css: str) -> str:
    """The CSP source that allows exactly the inline style ``css``."""
    return "'sha256-" + base64.b64encode(hashlib.sha256(css.encode()).digest()).decode() + "'"


#: Headers of the page: a CSP that allows its one inline style and nothing else (no script at all).
HTML_HEADERS: Final = {
    "Content-Security-Policy": (
        f"default-src 'none'; style-src {style_hash(CSS)}; img-src 'none'; base-uri 'none'; "
        "form-action 'none'; frame-ancestors 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


def escape(value: object) -> str:
    """``value`` as HTML text (quotes escaped too)."""
    return html.escape(str(value), quote=True)


def to_html(sheet: OrderSheet) -> str:
    """The sheet as a self-contained printable page (every value escaped)."""
    e = escape
    if sheet.ordered_at is not None:
        when = f"<dt>Ordered on</dt><dd>{e(_day(sheet.ordered_at))}</dd>"
    else:
        when = f"<dt>Proposed on</dt><dd>{e(_day(sheet.proposed_at))} (not yet ordered)</dd>"
    heads = "".join(
        f'<th colspan="{1 + (p.nominal_mm is not None)}">{e(p.name)}</th>' for p in sheet.parameters
    )
    units = "".join(
        f'<th><span class="unit">{e(p.unit or "value")}</span></th>'
        + ('<th><span class="unit">mm</span></th>' if p.nominal_mm is not None else "")
        for p in sheet.parameters
    )
    rows = []
    for s in sheet.slots:
        figures = "".join(
            f"<td>{e(ratio_text(v))}</td>" + (f'<td class="mm">{e(mm)}</td>' if mm is not None else "")
            for v, mm in zip(s.values, s.dimensions_mm, strict=True)
        )
        status = e(s.status.replace("_", " "))
        rows.append(
            f'<tr><td class="label">{e(s.label)}</td><td>{s.slot}</td>'
            f'<td class="status">{status}</td>{figures}</tr>'
        )
    nominal = ", ".join(
        f"{e(p.name)} {e(p.nominal_mm)} mm" for p in sheet.parameters if p.nominal_mm is not None
    )
    rule = (
        f"Absolute dimension = ratio &times; nominal size ({nominal}), rounded to the nearest "
        f"{e(sheet.precision_mm)} mm."
        if nominal
        else "No parameter has a nominal size: values are in their own units."
    )
    notes = f'<p class="note notes">{e(sheet.notes)}</p>' if sheet.notes else ""
    title = f"Order sheet: {sheet.campaign}, wafer {sheet.wafer_index}"
    return f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{e(title)}</title>
<style>{CSS}</style>
</head>
<body>
<main>
<h1>Order sheet</h1>
<p class="sub">{e(sheet.campaign)} &middot; wafer {sheet.wafer_index}</p>
<dl>
<dt>Campaign</dt><dd>{e(sheet.campaign)}</dd>
<dt>Wafer</dt><dd>{sheet.wafer_index} ({e(sheet.wafer_status)})</dd>
<dt>Purchase order</dt><dd>{e(sheet.po) or "&mdash;"}</dd>
{when}
<dt>Fabrication precision</dt><dd>{e(sheet.precision_mm)} mm</dd>
<dt>Generated</dt><dd>{e(sheet.generated_at.astimezone(UTC).strftime("%Y-%m-%d %H:%M UTC"))}</dd>
</dl>
<table>
<thead>
<tr><th class="label" rowspan="2">Slot label</th><th rowspan="2">Slot</th><th class="label" rowspan="2">Status</th>{heads}</tr>
<tr>{units}</tr>
</thead>
<tbody>
{chr(10).join(rows)}
</tbody>
</table>
<p class="note">{rule}</p>
{notes}
<div class="sign"><span>Ordered by</span><span>Date</span><span>Checked on arrival by</span></div>
</main>
</body>
</html>
"""
