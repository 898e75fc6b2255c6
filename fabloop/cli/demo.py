"""``fabloop demo``: run a small HPC-BBO campaign end to end on this machine (server + 2 sim workers)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer


def register(app: typer.Typer) -> None:
    """Add the ``demo`` command to the top-level ``fabloop`` app."""

    @app.command("demo")
    def demo(
        wafers: Annotated[
            int | None, typer.Option(min=1, max=1000, help="Wafers (fabrication cycles). [demo: 3]")
        ] = None,
        robots: Annotated[
            int | None, typer.Option(min=1, max=64, help="Robots per wafer (K). [demo: 5]")
        ] = None,
        trials: Annotated[
            int | None, typer.Option(min=1, max=10_000, help="Controller trials per robot. [demo: 8]")
        ] = None,
        n_init: Annotated[
            int | None, typer.Option(min=0, help="Random initial controllers. [demo: 3]")
        ] = None,
        sim_steps: Annotated[
            int | None,
            typer.Option(min=1, max=100_000, help="Control steps per episode (401 = 20 s). [demo: 200]"),
        ] = None,
        workers: Annotated[
            int | None, typer.Option(min=1, max=64, help="Simulation worker processes. [demo: 2]")
        ] = None,
        seed: Annotated[int, typer.Option(min=0, help="Campaign seed.")] = 1,
        preset: Annotated[
            str, typer.Option(help="demo (a few minutes) or paper (21 × 5 × 50, 401 steps).")
        ] = "demo",
        run_dir: Annotated[
            Path | None, typer.Option(help="Database, logs and results. [runs/demo/<UTC time>]")
        ] = None,
        report_dir: Annotated[
            Path | None, typer.Option(help="Also write a Markdown report + plot here.")
        ] = None,
        keep_serving: Annotated[
            bool, typer.Option("--keep-serving", help="Leave the server/dashboard up until Ctrl-C.")
        ] = False,
        timeout: Annotated[float | None, typer.Option(help="Give up after this many seconds.")] = None,
        no_live: Annotated[
            bool, typer.Option("--no-live", help="Plain progress lines instead of a live table.")
        ] = False,
        report_only: Annotated[
            Path | None, typer.Option(help="Only (re)write the results of an earlier run dir.")
        ] = None,
        note: Annotated[list[str] | None, typer.Option(help="A note for the report (repeatable).")] = None,
    ) -> None:
        """Start a server on a fresh SQLite DB, run an auto-fabricated contextual campaign with simulation
        workers, show progress, print the best robot and where the plots are, then stop everything."""
        from fabloop._threads import pin_threads

        pin_threads(1)
        from dataclasses import replace

        from fabloop.demo import PRESETS, DemoConfig, report_run, run_demo

        if report_only is not None:
            raise typer.Exit(report_run(report_only, report_dir, notes=tuple(note or ())))

        if preset not in PRESETS:
            typer.echo(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}", err=True)
            raise typer.Exit(2)
        config = DemoConfig(**PRESETS[preset])
        overrides: dict[str, Any] = {
            "wafers": wafers,
            "robots": robots,
            "trials": trials,
            "n_init": n_init,
            "sim_steps": sim_steps,
            "workers": workers,
            "timeout_s": timeout,
        }
        config = replace(
            config,
            **{k: v for k, v in overrides.items() if v is not None},
            seed=seed,
            run_dir=run_dir,
            report_dir=report_dir,
            keep_serving=keep_serving,
            live=False if no_live else None,
            notes=tuple(note or ()),
        )
        raise typer.Exit(run_demo(config))
