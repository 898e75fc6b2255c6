"""``fabloop wafer``: the staff's fabrication steps on a running server, by campaign name and wafer index.

``order`` → (the fab makes it) → ``fabricated`` (with the defective slots); ``amend`` corrects that record
while no robot of the wafer has a trial; ``cancel`` gives a wafer up; ``sheet`` saves its order sheet.
A record that makes every slot defective, and a cancel, ask for the campaign's name first
(:mod:`fabloop.cli.confirm`). The staff workflow is docs/runbook.md's.
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Annotated, Any

import typer

from fabloop.cli import confirm, names
from fabloop.cli.files import suggested_name, write_out
from fabloop.cli.remote import (
    DEFAULT_SERVER,
    JsonOption,
    ServerOption,
    TokenOption,
    answer,
    checked,
    client,
    fail,
)

app = typer.Typer(help="Wafers of a campaign on a running server (HTTP, staff token).", no_args_is_help=True)

CampaignArg = Annotated[str, typer.Argument(help="Campaign name (or id).", show_default=False)]
IndexArg = Annotated[int, typer.Argument(help="Wafer index (0, 1, ...).", show_default=False)]
NotesOption = Annotated[str, typer.Option("--notes", help="Free text kept with the record (PO, fab run).")]
DefectiveHelp = "Defective slots, comma-separated (e.g. 1,3; none for no slot)."


def require_reason(reason: str | None) -> str:
    """``--reason`` as given; missing or blank is refused (it is recorded with the event)."""
    if reason is None or not reason.strip():
        fail("--reason is required: say why (it is recorded with who did it)", 2)
    return reason.strip()


def summary(camp: dict[str, Any], waf: dict[str, Any]) -> str:
    """``wafer 0 of 'hexa-2' (id 5) fabricated: ready 0-2, 4; defective 3``."""
    by_status: dict[str, list[int]] = defaultdict(list)
    for r in waf["robots"]:
        by_status[r["status"]].append(r["slot"])
    robots = "; ".join(f"{status} {names.span(slots)}" for status, slots in by_status.items())
    return f"wafer {waf['index']} of {camp['name']!r} (id {waf['id']}) {waf['status']}: {robots}"


def _locate(client_: Any, campaign: str, index: int) -> tuple[dict[str, Any], dict[str, Any]]:
    camp = names.campaign(client_, campaign)
    return camp, names.wafer(client_, camp, index)


def _done(camp: dict[str, Any], waf: dict[str, Any], as_json: bool, then: str = "") -> None:
    if as_json:
        typer.echo(json.dumps(waf))
        return
    typer.echo(summary(camp, waf))
    if then:
        typer.echo(then)


def _record(
    route: str,
    verb: str,
    campaign: str,
    index: int,
    defective: str,
    extra: dict[str, str],
    yes: bool,
    server: str,
    token: str | None,
    as_json: bool,
) -> None:
    """Post a fabrication record (``fabricated``) or its correction (``fabrication``) with the defective
    slots; one that makes every slot defective is confirmed first."""
    with client(server, token) as c:
        camp, waf = _locate(c, campaign, index)
        bad = names.slots(defective, camp, waf)
        if bad and len(bad) == len(waf["robots"]):
            confirm.spend_wafer(
                camp["name"],
                f"This {verb} marks every slot ({names.span(bad)}) of wafer {waf['index']} of "
                f"{camp['name']!r} defective: the wafer completes with no robot to test and counts against "
                "the wafer budget.",
                yes=yes,
            )
        waf = answer(c.post(f"/api/v1/wafers/{waf['id']}/{route}", json={"defective_slots": bad, **extra}))
    _done(camp, waf, as_json)


@app.command("order")
def order(
    campaign: CampaignArg,
    index: IndexArg,
    po: Annotated[
        str, typer.Option("--po", help="Purchase order reference (printed on the order sheet).")
    ] = "",
    notes: NotesOption = "",
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Place the order of a proposed wafer (after reviewing its order sheet)."""
    with client(server, token) as c:
        camp, waf = _locate(c, campaign, index)
        waf = answer(c.post(f"/api/v1/wafers/{waf['id']}/order", json={"po": po, "notes": notes}))
    _done(
        camp,
        waf,
        as_json,
        f"next: when it arrives, fabloop wafer fabricated {camp['name']} {index} [--defective SLOTS]",
    )


@app.command("fabricated")
def fabricated(
    campaign: CampaignArg,
    index: IndexArg,
    defective: Annotated[str, typer.Option("--defective", help=DefectiveHelp)] = "",
    notes: NotesOption = "",
    yes: confirm.YesOption = False,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Record an ordered wafer's arrival with its defective slots; the good robots become ready."""
    _record("fabricated", "record", campaign, index, defective, {"notes": notes}, yes, server, token, as_json)


@app.command("amend")
def amend(
    campaign: CampaignArg,
    index: IndexArg,
    defective: Annotated[
        str | None,
        typer.Option("--defective", help="The corrected defective slots (e.g. 3; none for no slot)."),
    ] = None,
    reason: Annotated[str | None, typer.Option("--reason", help="Why the record was wrong.")] = None,
    yes: confirm.YesOption = False,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Correct a wafer's fabrication record (its defective slots) while no robot of it has a trial."""
    if defective is None:
        fail("--defective is required: the corrected defective slots (e.g. 3, or none)", 2)
    extra = {"reason": require_reason(reason)}
    _record("fabrication", "correction", campaign, index, defective, extra, yes, server, token, as_json)


@app.command("cancel")
def cancel(
    campaign: CampaignArg,
    index: IndexArg,
    reason: Annotated[str, typer.Option("--reason", help="Why (kept with the event).")] = "",
    yes: confirm.YesOption = False,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Cancel a wafer that is not complete; its unfinished robots fail and the next wafer is proposed."""
    with client(server, token) as c:
        camp, waf = _locate(c, campaign, index)
        confirm.spend_wafer(
            camp["name"],
            f"Cancelling wafer {index} of {camp['name']!r} ({waf['status']}) gives it up: its robots that "
            "are not done fail, and the planner proposes a new wafer from the data so far.",
            yes=yes,
        )
        waf = answer(c.post(f"/api/v1/wafers/{waf['id']}/cancel", json={"reason": reason}))
    _done(camp, waf, as_json)


@app.command("sheet")
def sheet(
    campaign: CampaignArg,
    index: IndexArg,
    fmt: Annotated[str, typer.Option("--format", help="csv | json | html")] = "csv",
    out: Annotated[
        str | None,
        typer.Option(
            "--out",
            help="File or folder to write (default <campaign>_wafer<INDEX>.<ext> here; - for stdout).",
        ),
    ] = None,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
) -> None:
    """Save a wafer's order sheet (one row per slot, the morphology to fabricate)."""
    if fmt not in ("csv", "json", "html"):
        fail(f"--format must be csv, json or html, not {fmt!r}", 2)
    with client(server, token) as c:
        camp, waf = _locate(c, campaign, index)
        response = checked(c.get(f"/api/v1/wafers/{waf['id']}/order-sheet", params={"format": fmt}))
    name = suggested_name(response, f"{names.slug(camp['name'])}_wafer{index}.{fmt}")
    write_out(response.content, out, name, "order sheet")
