"""The worker's one command line: ``fabloop worker`` and ``python -m workers`` are this command.

Every flag overrides the ``FABLOOP_WORKER_*`` environment variable of the same setting
(:class:`workers.config.WorkerSettings`), so a worker can run from the environment alone::

    FABLOOP_WORKER_SERVER_URL=http://lab:8000 FABLOOP_WORKER_TOKEN=... python -m workers --concurrency 2
"""

from __future__ import annotations

import json
import os
import sys
from typing import Annotated

import typer


def _one_blas_thread() -> None:
    """One BLAS/OpenMP thread per worker process (the slots are the parallelism)."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if "numpy" in sys.modules:  # loaded already (``fabloop worker``): cap the live pools too
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)


def worker(
    server: Annotated[
        str | None, typer.Option("--server", help="Server URL (FABLOOP_WORKER_SERVER_URL).")
    ] = None,
    token: Annotated[
        str | None, typer.Option("--token", help="Worker API token (FABLOOP_WORKER_TOKEN).")
    ] = None,
    concurrency: Annotated[int | None, typer.Option(help="Robots tuned in parallel.")] = None,
    evaluator: Annotated[str | None, typer.Option(help="sim | manual | command.")] = None,
    command: Annotated[
        str | None, typer.Option(help="Program for --evaluator command, e.g. 'drive.py --port 3'.")
    ] = None,
    command_timeout: Annotated[float | None, typer.Option(help="Seconds a command trial may take.")] = None,
    station: Annotated[str | None, typer.Option(help="Test stand recorded in real trials.")] = None,
    operator: Annotated[str | None, typer.Option(help="Operator recorded in real trials.")] = None,
    name: Annotated[str | None, typer.Option(help="Worker name (default host/pid).")] = None,
    campaign: Annotated[int | None, typer.Option(help="Only claim robots of this campaign id.")] = None,
    sim_steps: Annotated[
        int | None, typer.Option(help="Control steps per simulated episode (default 401).")
    ] = None,
    episode_s: Annotated[
        float | None,
        typer.Option(
            "--episode-s", help="Manual evaluator: how long to run the gait, s (default: the sim's 20.05)."
        ),
    ] = None,
    idle: Annotated[float | None, typer.Option(help="Mean wait when nothing is ready, s.")] = None,
    once: Annotated[bool, typer.Option("--once", help="Tune at most one robot per slot, then exit.")] = False,
    log_json: Annotated[
        bool, typer.Option("--log-json", help="Structured logs, one JSON object per line.")
    ] = False,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No live progress lines.")] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the exit summary as one JSON object.")
    ] = False,
) -> None:
    """Run a worker daemon until SIGTERM/SIGINT (graceful: the current trial is posted, the robot released)."""
    _one_blas_thread()
    from pydantic import ValidationError

    from workers.config import WorkerSettings
    from workers.daemon import format_summary, run_daemon

    flags = {
        "server_url": server,
        "token": token,
        "concurrency": concurrency,
        "evaluator": evaluator,
        "command": command,
        "command_timeout_s": command_timeout,
        "station": station,
        "operator": operator,
        "name": name,
        "campaign_id": campaign,
        "sim_steps": sim_steps,
        "episode_s": episode_s,
        "idle_s": idle,
        "once": once or None,
        "log_json": log_json or None,
        "progress": False if no_progress else None,
    }
    try:
        settings = WorkerSettings.model_validate({k: v for k, v in flags.items() if v is not None})
    except ValidationError as exc:
        typer.echo(f"invalid worker settings:\n{exc}", err=True)
        raise typer.Exit(2) from None
    code, summary = run_daemon(settings)
    typer.echo(json.dumps(summary) if as_json else format_summary(summary))
    raise typer.Exit(code)


def main() -> None:
    """``python -m workers``: the same command, on its own."""
    app = typer.Typer(add_completion=False)
    app.command()(worker)
    app(prog_name="python -m workers")
