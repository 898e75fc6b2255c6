"""``fabloop sim ...``: evaluate a (morphology, controller) pair, render its gait, list the parameters.

Bad input (a wrong number of values, a non-number, NaN, a value out of bounds) prints one line naming
the parameter and its bounds to stderr and exits with status 2.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import typer

if TYPE_CHECKING:
    from sim.cpg import CpgParams
    from sim.morphology import Morphology

app = typer.Typer(no_args_is_help=True)

_MORPHOLOGY_HELP = (
    "3 comma-separated leg scales: leg_scale_front,leg_scale_mid,leg_scale_rear, each in [0.7, 1.4]."
)
_CONTROLLER_HELP = (
    "8 comma-separated CPG parameters: cpg_freq,phase_offset,amp_vert,amp_horiz,offset_vert,offset_horiz,"
    "gain_left,gain_right (see `fabloop sim params`)."
)


@app.callback()
def _group() -> None:
    """Simulated hexapod commands."""


def _fail(message: str) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def parse_vector(text: str, what: str) -> list[float]:
    """Parse ``"1.0,1.0,1.0"`` into floats; a non-number fails with a message naming ``what``."""
    items = [t.strip() for t in text.split(",")]
    if not text.strip() or any(not t for t in items):
        raise ValueError(f"{what} must be comma-separated numbers, got {text!r}")
    values = []
    for i, token in enumerate(items):
        try:
            values.append(float(token))
        except ValueError:
            raise ValueError(f"{what}: value {i + 1} ({token!r}) is not a number") from None
    return values


def _inputs(morphology: str, controller: str) -> tuple[Morphology, CpgParams]:
    from sim.cpg import CpgParams
    from sim.morphology import Morphology

    try:
        morph = Morphology.from_sequence(parse_vector(morphology, "morphology"))
        ctrl = CpgParams.from_sequence(parse_vector(controller, "controller"))
    except ValueError as exc:
        _fail(str(exc))
    return morph, ctrl


@app.command("evaluate")
def evaluate_cmd(
    morphology: str = typer.Option("1.0,1.0,1.0", "--morphology", "-m", help=_MORPHOLOGY_HELP),
    controller: str = typer.Option(..., "--controller", "-c", help=_CONTROLLER_HELP),
    reward_mode: str = typer.Option(
        "forward", "--reward-mode", help="forward: dx - 0.1|dy| (default); paper_code: the authors' |...|."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
) -> None:
    """Simulate one 20.05-s episode and print the reward, displacement and wall time."""
    from fabloop._threads import pin_threads

    pin_threads(1)
    from sim.config import REWARD_MODES, SimConfig
    from sim.rollout import SimEvaluator

    if reward_mode not in REWARD_MODES:
        _fail(f"--reward-mode must be one of {', '.join(REWARD_MODES)}, got {reward_mode!r}")
    morph, ctrl = _inputs(morphology, controller)
    config = SimConfig(reward_mode=reward_mode)  # type: ignore[arg-type]  (checked above)
    with SimEvaluator(config) as evaluator:
        result = evaluator.evaluate(morph, ctrl)
    out = result.to_dict()
    out["morphology"] = list(morph.as_tuple())
    out["controller"] = list(ctrl.as_tuple())
    if json_out:
        typer.echo(json.dumps(out))
        return
    typer.echo(f"reward               {result.reward:10.4f} m  ({result.reward_mode})")
    typer.echo(f"dx, dy               {result.dx:10.4f} m  {result.dy:.4f} m")
    typer.echo(f"final height         {result.final_height_m:10.4f} m")
    typer.echo(f"fell over            {result.fell_over!s:>10}")
    typer.echo(f"saturated commands   {100.0 * result.saturation_fraction:9.1f} %")
    typer.echo(
        f"wall time            {result.wall_s:10.3f} s  ({config.episode_s / result.wall_s:.0f}x real time)"
    )
    typer.echo(f"config hash          {result.config_hash:>10}")


@app.command("render")
def render_cmd(
    morphology: str = typer.Option("1.0,1.0,1.0", "--morphology", "-m", help=_MORPHOLOGY_HELP),
    controller: str = typer.Option(..., "--controller", "-c", help=_CONTROLLER_HELP),
    out: Path = typer.Option(Path("gait.gif"), "--out", "-o", help="Output file: .gif (animation) or .png."),
    duration_s: float = typer.Option(
        4.0, "--duration-s", help="GIF length, s (a PNG is taken at this time)."
    ),
    fps: float = typer.Option(10.0, "--fps", help="GIF frame rate (at most 20)."),
    width: int = typer.Option(320, "--width", help="Image width, px."),
    height: int = typer.Option(240, "--height", help="Image height, px."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
) -> None:
    """Render the gait with PyBullet's CPU renderer: an animated GIF, or a PNG snapshot if --out ends in .png."""
    from fabloop._threads import pin_threads

    pin_threads(1)
    from sim.render import render_gif, render_snapshot

    morph, ctrl = _inputs(morphology, controller)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".png"):
        _fail(f"--out must end in .gif or .png, got {str(out)!r}")
    try:
        if suffix == ".png":
            path = render_snapshot(morph, ctrl, out, at_s=duration_s, width=width, height=height)
        else:
            path = render_gif(morph, ctrl, out, duration_s=duration_s, fps=fps, width=width, height=height)
    except ValueError as exc:
        _fail(str(exc))
    size = path.stat().st_size
    if json_out:
        typer.echo(json.dumps({"path": str(path), "bytes": size, "format": suffix[1:]}))
    else:
        typer.echo(f"wrote {path} ({size / 1024:.0f} kB)")


@app.command("params")
def params_cmd(
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
) -> None:
    """List the morphology and controller parameters with their bounds and units."""
    from sim.cpg import CONTROLLER_PARAMS
    from sim.morphology import MORPHOLOGY_PARAMS

    groups = {"morphology": MORPHOLOGY_PARAMS, "controller": CONTROLLER_PARAMS}
    if json_out:
        typer.echo(json.dumps({k: [p._asdict() for p in v] for k, v in groups.items()}))
        return
    for name, params in groups.items():
        typer.echo(f"{name} ({len(params)} values, in this order):")
        for p in params:
            typer.echo(f"  {p.name:<16} [{p.low:8.4f}, {p.high:8.4f}]  {p.unit}")
