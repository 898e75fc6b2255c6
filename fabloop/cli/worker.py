"""``fabloop worker``: the worker daemon (claim a robot, tune its controller, post every trial, repeat).

The command is :func:`workers.cli.worker`, which ``python -m workers`` runs too: one set of flags.
"""

from __future__ import annotations

import typer

from workers.cli import worker


def register(app: typer.Typer) -> None:
    """Add the ``worker`` command to the top-level ``fabloop`` app."""
    app.command("worker")(worker)
