"""Confirmation before a command that spends a wafer (a cancel, a fabrication record with every slot
defective): the person types the campaign's name; a shell with no terminal on stdin needs ``--yes``."""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from fabloop.cli.remote import fail

YesOption = Annotated[
    bool,
    typer.Option("--yes", help="Do not ask for confirmation (scripts; nothing asks without a terminal)."),
]


def interactive() -> bool:
    """Whether a person can answer a prompt (stdin is a terminal)."""
    return sys.stdin.isatty()


def spend_wafer(campaign_name: str, consequence: str, *, yes: bool) -> None:
    """Ask the person to type ``campaign_name`` before ``consequence`` happens, or exit without it.

    Args:
        campaign_name: What must be typed.
        consequence: One sentence saying what the command is about to do.
        yes: ``--yes`` was given: do not ask.
    """
    if yes:
        return
    if not interactive():
        fail(f"{consequence} Refused without --yes (no terminal to confirm on); nothing changed.", 2)
    typer.echo(consequence, err=True)
    typed = typer.prompt(
        f"Type the campaign name ({campaign_name}) to confirm", default="", show_default=False, err=True
    )
    if typed.strip() != campaign_name:
        fail("not confirmed (the name typed is not the campaign's); nothing changed", 1)
