"""``fabloop bench suite``: hierarchical test functions with known optima (issue 16).

Runs contextual and non-contextual HPC-BBO (the engine loop of ``bench compare``), random search and
an Optuna TPE peer on the families of :mod:`fabloop.bench.suite_functions`, at equal experiments, and
reports the median normalised regret after each wafer, the share of controller coordinates proposed on
a bound and the share of near-duplicate proposals (definitions: :mod:`fabloop.bench.suite_report`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    """Add this benchmark's command to ``fabloop bench``."""
    app.command("suite")(suite)


def suite(
    preset: Annotated[
        str,
        typer.Option(
            help="quick (2 families, 2 seeds, 2x5x5; < 60 s) or full (7 families, 10 seeds, 4x5x12)."
        ),
    ] = "quick",
    seeds: Annotated[int | None, typer.Option(help="Seeds 0..N-1 (default: the preset's).", min=1)] = None,
    wafers: Annotated[
        int | None,
        typer.Option(
            help="Wafers per campaign (default: the preset's; the first wafers are the same).", min=1
        ),
    ] = None,
    jobs: Annotated[int, typer.Option(help="Worker processes, one (family, method, seed) each.", min=1)] = 1,
    families: Annotated[
        str | None, typer.Option(help="Comma-separated families, or 'all' (default: the preset's).")
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated methods, or 'all': hpc-bbo-contextual, hpc-bbo, random, tpe-robot, tpe-joint "
            "(default), hpc-bbo-contextual-parallel."
        ),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Write rows, manifest, summary.json, table.md and figures here.")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
) -> None:
    """Benchmark the controller and morphology search on hierarchical test functions with known optima."""
    from fabloop.bench.suite_functions import FAMILIES
    from fabloop.bench.suite_methods import DEFAULT_METHODS, SUITE_METHODS
    from fabloop.bench.suite_report import markdown_table
    from fabloop.bench.suite_run import SUITE_PRESETS, parse_list, run_suite

    if preset not in SUITE_PRESETS:
        raise typer.BadParameter(
            f"unknown preset {preset!r}; choose from {', '.join(SUITE_PRESETS)}", param_hint="--preset"
        )
    p = SUITE_PRESETS[preset]
    if wafers is not None:
        # Campaigns run wafer after wafer, so a shorter one gives the same numbers for its wafers.
        p = dataclasses.replace(p, campaign=dataclasses.replace(p.campaign, n_wafers=wafers))
    try:
        fam_list = parse_list(families, tuple(FAMILIES), p.families, "families")
        method_list = parse_list(methods, SUITE_METHODS, DEFAULT_METHODS, "methods")
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    n_seeds = seeds if seeds is not None else p.n_seeds
    argv = [
        "fabloop bench suite",
        f"--preset {preset}",
        f"--seeds {n_seeds}",
        *([f"--wafers {wafers}"] if wafers is not None else []),
        f"--jobs {jobs}",
        f"--families {','.join(fam_list)}",
        f"--methods {','.join(method_list)}",
        *([f"--out {out}"] if out is not None else []),
    ]
    t0 = time.perf_counter()
    try:
        summary = run_suite(
            p,
            families=fam_list,
            methods=method_list,
            seeds=list(range(n_seeds)),
            jobs=jobs,
            argv=argv,
            out_dir=out,
            log=None if json_out else (lambda msg: typer.echo(msg, err=True)),
        )
    except RuntimeError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if json_out:
        typer.echo(json.dumps(summary))
        return
    typer.echo(markdown_table(summary))
    typer.echo(
        f"{len(summary['runs'])} runs in {time.perf_counter() - t0:.0f} s" + (f" -> {out}" if out else "")
    )
