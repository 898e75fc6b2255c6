"""``fabloop robot``: staff corrections of one robot under test, by campaign name, wafer index and slot.

``broken`` takes a robot out of testing (its trials are kept, its wafer's planning goes on without it);
``return`` puts a ``needs_attention`` robot back into service once the cause is fixed. Both record who
and why (docs/runbook.md).
"""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from fabloop.cli import names
from fabloop.cli.remote import DEFAULT_SERVER, JsonOption, ServerOption, TokenOption, answer, client
from fabloop.cli.wafer import CampaignArg, IndexArg, require_reason

app = typer.Typer(help="Robots of a wafer on a running server (HTTP, staff token).", no_args_is_help=True)

SlotArg = Annotated[
    int, typer.Argument(help="Slot of the robot on its wafer (0, 1, ...).", show_default=False)
]
ReasonOption = Annotated[str | None, typer.Option("--reason", help="Why (recorded with the event).")]


def _act(
    action: str, campaign: str, index: int, slot: int, reason: str | None, server: str, token: str | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    why = require_reason(reason)
    with client(server, token) as c:
        camp = names.campaign(c, campaign)
        waf = names.wafer(c, camp, index)
        rob = names.robot(camp, waf, slot)
        return camp, answer(c.post(f"/api/v1/robots/{rob['id']}/{action}", json={"reason": why}))


def _say(camp: dict[str, Any], index: int, rob: dict[str, Any], as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(rob))
        return
    typer.echo(
        f"robot at wafer {index} slot {rob['slot']} of {camp['name']!r} (id {rob['id']}) is {rob['status']} "
        f"({rob['n_trials']} trials kept)"
    )


@app.command("broken")
def broken(
    campaign: CampaignArg,
    index: IndexArg,
    slot: SlotArg,
    reason: ReasonOption = None,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Mark a robot broken during testing: its claim ends, its trials are kept, it is not tested again."""
    camp, rob = _act("broken", campaign, index, slot, reason, server, token)
    _say(camp, index, rob, as_json)


@app.command("return")
def return_to_service(
    campaign: CampaignArg,
    index: IndexArg,
    slot: SlotArg,
    reason: ReasonOption = None,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Return a needs_attention robot to service (ready again, its failure count reset)."""
    camp, rob = _act("return", campaign, index, slot, reason, server, token)
    _say(camp, index, rob, as_json)
