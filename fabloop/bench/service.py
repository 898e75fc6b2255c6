"""Benchmark: placeholder until its issue lands."""

import typer


def register(app: typer.Typer) -> None:
    """Add this benchmark's commands to ``fabloop bench``."""
