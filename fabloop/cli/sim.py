"""``fabloop sim ...``: evaluate a (morphology, controller) pair, render its gait, list the parameters, and
audit the best robots of a run (``audit``: re-simulated under refined settings, with credibility flags).

Bad input (a wrong number of values, a non-number, NaN, a value out of bounds) prints one line naming
the parameter and its bounds to stderr and exits with status 2.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, cast

import typer

if TYPE_CHECKING:
    from rich.console import JustifyMethod

    from sim.config import RewardMode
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
    reality_name: str = typer.Option(
        "",
        "--reality",
        help="Play a stand: the robot in a reality of sim.reality (mild, moderate, large: other friction, "
        "actuator limits, masses, and a noisy reward); default: the simulator itself.",
    ),
    noise_seed: int | None = typer.Option(
        None, "--noise-seed", help="Seed of the reality's reward noise (default: fresh entropy)."
    ),
) -> None:
    """Simulate one 20.05-s episode and print the reward, displacement and wall time."""
    from fabloop._threads import pin_threads

    pin_threads(1)
    import numpy as np

    from sim.config import REWARD_MODES, SimConfig
    from sim.reality import REALITIES, RealityEvaluator
    from sim.rollout import SimEvaluator

    if reward_mode not in REWARD_MODES:
        _fail(f"--reward-mode must be one of {', '.join(REWARD_MODES)}, got {reward_mode!r}")
    if reality_name and reality_name not in REALITIES:
        _fail(f"--reality must be one of {', '.join(REALITIES)}, got {reality_name!r}")
    morph, ctrl = _inputs(morphology, controller)
    config = SimConfig(reward_mode=cast("RewardMode", reward_mode))  # checked above
    if reality_name:
        with RealityEvaluator(reality_name, config) as stand:
            result = stand.evaluate(morph.as_tuple(), ctrl.as_tuple(), rng=np.random.default_rng(noise_seed))
    else:
        with SimEvaluator(config) as evaluator:
            result = evaluator.evaluate(morph, ctrl)
    out = result.to_dict()
    if reality_name:
        out["reality"] = reality_name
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
    typer.echo(f"airborne             {100.0 * result.airborne_fraction:9.1f} %")
    typer.echo(f"joint power          {result.power_peak_w:10.1f} W peak  {result.power_mean_w:.1f} W mean")
    typer.echo(
        f"stance-foot slip     {result.stance_slip_m_s:10.3f} m/s  "
        f"({result.slip_ratio:.2f}x the body's {result.body_speed_m_s:.3f} m/s)"
    )
    typer.echo(
        f"no-slip bound        {result.noslip_bound_m:10.3f} m  (distance {result.noslip_ratio:.2f}x the bound)"
    )
    typer.echo(f"peak pitch, roll     {result.pitch_peak_deg:10.2f} deg  {result.roll_peak_deg:.2f} deg")
    typer.echo(f"peak contact force   {result.contact_force_peak_bw:10.2f} x body weight")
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


@app.command("audit")
def audit_cmd(
    source: Path = typer.Argument(
        ...,
        help="A bench-compare run directory (rows.jsonl, rows.jsonl.gz or rows/*.jsonl) or rows file, "
        "a campaign export JSON, or a JSON list of (morphology, controller) pairs.",
    ),
    top: int = typer.Option(10, "--top", "-n", min=1, help="Audit the N best distinct robots."),
    steps: int | None = typer.Option(
        None, "--steps", min=1, help="Control steps per episode (default: the full episode, 401)."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
    fail_on_flag: bool = typer.Option(
        False, "--fail-on-flag", help="Exit with status 1 if any robot is flagged (default: 0 regardless)."
    ),
) -> None:
    """Re-simulate the best robots under default settings, 2x solver iterations and half the time step
    (actuator response held fixed); show rewards, changes and credibility figures, and flag robots that
    lose > 25 % under a refinement, are airborne > 30 % of the time or beat their no-slip bound by > 20 %."""
    from fabloop._threads import pin_threads

    pin_threads(1)
    from sim.audit import THRESHOLDS, audit, best_distinct, load_robots, settings_summary
    from sim.config import SimConfig

    try:
        kind, candidates = load_robots(source)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        _fail(f"cannot read {source}: {exc}")
    robots = best_distinct(candidates, top)
    if not robots:
        _fail(f"{source} holds no robots")
    config = SimConfig() if steps is None else SimConfig(n_control_steps=steps)

    def progress(i: int, n: int, robot: object) -> None:
        if not json_out:
            typer.echo(f"  re-simulating robot {i + 1}/{n} ...", err=True)

    try:
        entries = audit(robots, config, progress=progress)
    except ValueError as exc:
        _fail(str(exc))
    n_flagged = sum(e.flagged for e in entries)
    summary = {
        "source": str(source),
        "kind": kind,
        "n_candidates": len(candidates),
        "top": top,
        "settings": settings_summary(config),
        "thresholds": THRESHOLDS,
        "robots": [e.to_dict() for e in entries],
        "n_robots": len(entries),
        "n_flagged": n_flagged,
    }
    if json_out:
        typer.echo(json.dumps(summary))
    else:
        _print_audit(summary)
    if fail_on_flag and n_flagged:
        raise typer.Exit(code=1)


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{value:+.0f} %"


def _print_audit(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    settings = summary["settings"]
    table = Table(
        title=f"credibility audit: {summary['n_robots']} best of {summary['n_candidates']} "
        f"({summary['kind']}: {summary['source']})",
        title_justify="left",
    )
    columns: tuple[tuple[str, JustifyMethod], ...] = (
        ("#", "right"),
        ("leg scales", "left"),
        ("logged m", "right"),
        ("default m", "right"),
        ("2x iter m", "right"),
        ("dt/2 m", "right"),
        ("air %", "right"),
        ("P peak/mean W", "right"),
        ("slip", "right"),
        ("/no-slip", "right"),
        ("pitch/roll deg", "right"),
        ("flags", "left"),
        ("from", "left"),
    )
    for name, justify in columns:
        table.add_column(name, justify=justify, no_wrap=True)
    for r in summary["robots"]:
        f, rw, ch = r["figures"], r["rewards"], r["change_pct"]
        logged = "" if r["logged_reward"] is None else f"{r['logged_reward']:.2f}"
        table.add_row(
            str(r["rank"]),
            ",".join(f"{v:.2f}" for v in r["morphology"]),
            logged,
            f"{rw['default']:.2f}",
            f"{rw['solver_x2']:.2f} ({_pct(ch['solver_x2'])})",
            f"{rw['dt_half']:.2f} ({_pct(ch['dt_half'])})",
            f"{100.0 * f['airborne_fraction']:.0f}",
            f"{f['power_peak_w']:.0f}/{f['power_mean_w']:.1f}",
            f"{f['slip_ratio']:.2f}",
            f"{f['noslip_ratio']:.2f}",
            f"{f['pitch_peak_deg']:.1f}/{f['roll_peak_deg']:.1f}",
            "; ".join(r["flags"]) or "ok",
            r["label"],
            style="red" if r["flagged"] else None,
        )
    probe = Console()
    console = Console(width=probe.width if probe.is_terminal else 240)
    console.print(table)
    d, s2, h = settings["default"], settings["solver_x2"], settings["dt_half"]
    typer.echo(
        f"settings: default {d['config_hash']} (dt {d['time_step_s']:.6g} s, {d['solver_iterations']} iterations, "
        f"{d['n_control_steps']} control steps); 2x iter {s2['config_hash']}; dt/2 {h['config_hash']}"
    )
    t = summary["thresholds"]
    typer.echo(
        f"flag rules: a refinement costs > {t['max_refinement_loss_pct']:.0f} % of the reward, airborne > "
        f"{100.0 * t['max_airborne_fraction']:.0f} % of the time, or distance > {t['max_noslip_ratio']:.2f}x "
        "the no-slip bound"
    )
    typer.echo(f"{summary['n_flagged']} of {summary['n_robots']} robots flagged")
