"""The lab's names for what the server knows by id: a campaign by name, a wafer by index, a robot by slot.

Resolved through the server's list routes (``GET /api/v1/campaigns`` pages, ``GET
/api/v1/campaigns/{id}/wafers``). A name that names nothing, or several campaigns, is one line that says
what exists, and exit 2 (nothing was sent to change anything).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Any

from fabloop.cli.remote import answer, fail

PAGE = 1000


def span(numbers: Iterable[int]) -> str:
    """``[0, 1, 2, 4, 6, 7]`` as ``"0-2, 4, 6, 7"``."""
    values = sorted(set(numbers))
    runs: list[str] = []
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        if j - i >= 2:
            runs.append(f"{values[i]}-{values[j]}")
        else:
            runs += [str(v) for v in values[i : j + 1]]
        i = j + 1
    return ", ".join(runs)


def slug(text: str) -> str:
    """``text`` as a file-name part: lower-case ASCII letters, digits and single dashes (the server's
    rule for the file names it suggests)."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:60].strip("-") or "campaign"


def all_campaigns(client: Any) -> list[dict[str, Any]]:
    """Every campaign on the server, newest first (every page)."""
    items: list[dict[str, Any]] = []
    params: dict[str, Any] = {"limit": PAGE}
    while True:
        page = answer(client.get("/api/v1/campaigns", params=params))
        items += page["items"]
        if not page.get("next_cursor"):
            return items
        params["after"] = page["next_cursor"]


def campaign(client: Any, ref: str) -> dict[str, Any]:
    """The campaign named ``ref`` (or, if none is, whose id is ``ref``).

    Two campaigns with the name (an imported copy, say) are refused with their ids.
    """
    campaigns = all_campaigns(client)
    named = [c for c in campaigns if c["name"] == ref]
    if len(named) == 1:
        return named[0]
    if len(named) > 1:
        ids = ", ".join(str(c["id"]) for c in sorted(named, key=lambda c: c["id"]))
        fail(f"{len(named)} campaigns are named {ref!r} (ids {ids}); give the id instead", 2)
    if ref.isdigit():
        for c in campaigns:
            if c["id"] == int(ref):
                return c
    if not campaigns:
        fail(f"there is no campaign {ref!r}: the server has no campaigns yet", 2)
    known = ", ".join(f"{c['name']!r} ({c['id']})" for c in campaigns[:10])
    more = f" and {len(campaigns) - 10} more (fabloop campaign list)" if len(campaigns) > 10 else ""
    fail(f"there is no campaign {ref!r}; campaigns (id): {known}{more}", 2)


def wafers(client: Any, camp: dict[str, Any]) -> list[dict[str, Any]]:
    """The campaign's wafers by index, each with its robots."""
    return list(answer(client.get(f"/api/v1/campaigns/{camp['id']}/wafers"))["items"])


def wafer(client: Any, camp: dict[str, Any], index: int) -> dict[str, Any]:
    """Wafer ``index`` of the campaign."""
    items = wafers(client, camp)
    for w in items:
        if w["index"] == index:
            return w
    have = f"has wafers {span(w['index'] for w in items)}" if items else "has no wafers yet"
    fail(f"campaign {camp['name']!r} {have}; there is no wafer {index}", 2)


def robot(camp: dict[str, Any], waf: dict[str, Any], slot: int) -> dict[str, Any]:
    """The robot in ``slot`` of the wafer."""
    for r in waf["robots"]:
        if r["slot"] == slot:
            return r
    fail(
        f"wafer {waf['index']} of campaign {camp['name']!r} has slots {span(r['slot'] for r in waf['robots'])}; "
        f"there is no slot {slot}",
        2,
    )


def slots(text: str, camp: dict[str, Any], waf: dict[str, Any], *, option: str = "--defective") -> list[int]:
    """``"1,3"`` as ``[1, 3]``, each a slot of the wafer (``""`` or ``none``: no slot)."""
    if text.strip().lower() in ("", "none"):
        return []
    parsed: list[int] = []
    for part in text.split(","):
        item = part.strip()
        if not re.fullmatch(r"\d+", item):
            fail(f"{option}: {item!r} is not a slot number; give slots like 1,3 (or none)", 2)
        parsed.append(int(item))
    repeated = sorted({s for s in parsed if parsed.count(s) > 1})
    if repeated:
        fail(f"{option}: slot {span(repeated)} is listed twice", 2)
    have = {r["slot"] for r in waf["robots"]}
    unknown = sorted(set(parsed) - have)
    if unknown:
        fail(
            f"{option}: wafer {waf['index']} of campaign {camp['name']!r} has slots {span(have)}; "
            f"there is no slot {span(unknown)}",
            2,
        )
    return sorted(parsed)
