"""``fabloop sim ...``: placeholder until the sim issue lands."""

import typer

app = typer.Typer(no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Simulated hexapod commands."""
