"""``fabloop bench compare`` and ``fabloop bench report``: the paper's comparison (issue 7).

``compare`` runs HPC-BBO (contextual, non-contextual, and the workers' parallel contextual schedule)
against standard BO, CMA-ES and random search in-process on the PyBullet hexapod, one process per
(method, seed), one JSONL row per evaluation (see :mod:`fabloop.bench.compare_run`). ``report`` turns a
run directory into Fig. 3, the cycle tables, cycles-to-target, Table I and Fig. 4, with a markdown
report (see :mod:`fabloop.bench.compare_report`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    """Add this benchmark's commands to ``fabloop bench``."""
    app.command("compare")(compare)
    app.command("report")(report)


def compare(
    preset: Annotated[
        str, typer.Option(help="Budget: quick (CI, < 3 min), reduced (6x5x30) or paper (21x5x50).")
    ] = "quick",
    methods: Annotated[
        str,
        typer.Option(
            help="Comma-separated methods, or 'all': hpc-bbo-contextual, hpc-bbo, hpc-bbo-contextual-parallel, "
            "standard-bo, cma-es, random."
        ),
    ] = "all",
    seeds: Annotated[int | None, typer.Option(help="Seeds 0..N-1 (default: the preset's).", min=1)] = None,
    wafers: Annotated[
        int | None,
        typer.Option(help="HPC-BBO wafers (fabrication cycles) per run (default: the preset's).", min=1),
    ] = None,
    jobs: Annotated[int, typer.Option(help="Worker processes, one (method, seed) run each.", min=1)] = 1,
    out: Annotated[Path | None, typer.Option(help="Run directory (default runs/<preset>).")] = None,
    resume: Annotated[
        bool, typer.Option(help="Continue the run in --out: skip finished runs, replay partial ones.")
    ] = False,
    progress: Annotated[bool, typer.Option(help="Rich progress bar on stderr.")] = True,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Run the paper's comparison of HPC-BBO against standard BO, CMA-ES and random search."""
    import dataclasses

    from fabloop.bench.compare_presets import PRESETS
    from fabloop.bench.compare_run import parse_methods, run_compare

    if preset not in PRESETS:
        raise typer.BadParameter(
            f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}", param_hint="--preset"
        )
    p = PRESETS[preset]
    if wafers is not None:
        # A shorter campaign: the same runs cut after `wafers` cycles (the manifest records n_wafers).
        p = dataclasses.replace(p, n_wafers=wafers)
    try:
        method_list = parse_methods(methods)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--methods") from exc
    out_dir = out if out is not None else Path("runs") / preset
    n_seeds = seeds if seeds is not None else p.n_seeds
    try:
        result = run_compare(
            out_dir,
            p,
            method_list,
            list(range(n_seeds)),
            jobs=jobs,
            resume=resume,
            argv=[
                "fabloop bench compare",
                f"--preset {preset}",
                f"--methods {','.join(method_list)}",
                f"--seeds {n_seeds}",
                *([f"--wafers {wafers}"] if wafers is not None else []),
                f"--jobs {jobs}",
                f"--out {out_dir}",
                *(["--resume"] if resume else []),
            ],
            show_progress=progress and not json_out,
        )
    except (FileExistsError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if json_out:
        typer.echo(json.dumps({k: v for k, v in result.items() if k != "manifest"} | {"preset": p.to_dict()}))
        return
    typer.echo(f"{len(result['runs'])} run(s) done, {result['skipped']} already finished -> {out_dir}")
    for r in result["runs"]:
        typer.echo(
            f"  {r['method']:<28} seed {r['seed']}: {r['n_rows']} evaluations, best {r['best']:.3f}, "
            f"{r['wall_s']:.0f} s ({r['replayed']} replayed)"
        )


def report(
    run: Annotated[Path, typer.Option(help="Run directory written by `fabloop bench compare`.")],
    out: Annotated[
        Path | None, typer.Option(help="Report directory (default docs/results/<run name>).")
    ] = None,
    cross_eval: Annotated[bool, typer.Option(help="Table I: simulate the 16 cross-evaluations.")] = True,
    include_partial: Annotated[
        bool, typer.Option(help="Use the complete cycles of unfinished runs (counted in the tables).")
    ] = True,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON object (the headline numbers).")
    ] = False,
) -> None:
    """Fig. 3, the cycle tables, cycles-to-target, Table I and Fig. 4 of a comparison run, as markdown + PNG."""
    from fabloop.bench.compare_report import write_report

    out_dir = out if out is not None else Path("docs/results") / run.name
    command = (
        f"fabloop bench report --run {run} --out {out_dir}"
        + ("" if cross_eval else " --no-cross-eval")
        + ("" if include_partial else " --no-include-partial")
    )
    try:
        summary = write_report(
            run, out_dir, cross_eval=cross_eval, include_partial=include_partial, command=command
        )
    except (FileNotFoundError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if json_out:
        typer.echo(json.dumps(summary["headline"]))
        return
    typer.echo(f"report -> {out_dir / 'README.md'}")
    for line in summary["headline"]["lines"]:
        typer.echo(f"  {line}")
