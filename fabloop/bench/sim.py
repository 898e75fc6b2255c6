"""``fabloop bench sim``: episode speed of the simulated hexapod, and (``--landscape``) its reward landscape.

Speed: ``--episodes`` full 20.05-s episodes on one reused client, each timed from the rebuild of the body
to the reward (what a worker pays per trial); the target is >= 30x real time on one core.

Landscape: 200 uniform random controllers on 3 morphologies. It reports how the rewards spread (not all
near zero, not all saturated), whether each morphology has its own best controller, the transplant
table of those best controllers (rows = controllers, columns = morphologies, as in the paper's Table I),
and how much the 5 best rewards of each morphology move under a 1e-6 nudge of the controller (the
deterministic "noise" of chaotic gaits that an optimiser sees near the top).
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

import typer

#: The issue's speed target: one 20.05-s episode in <= 0.67 s.
TARGET_REAL_TIME_FACTOR = 30.0


def register(app: typer.Typer) -> None:
    """Add this benchmark's commands to ``fabloop bench``."""

    @app.command("sim")
    def sim_bench(
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
        episodes: int = typer.Option(20, "--episodes", "-n", min=1, help="Episodes timed."),
        landscape: bool = typer.Option(
            False, "--landscape", help="Also sample the reward landscape (3 morphologies x --controllers)."
        ),
        controllers: int = typer.Option(
            200, "--controllers", min=2, help="Random controllers of --landscape."
        ),
        seed: int = typer.Option(0, help="Seed of the random controllers."),
    ) -> None:
        """Time simulated episodes (p50, p90, real-time factor); with --landscape, sample the rewards."""
        from fabloop._threads import pin_threads

        pin_threads(1)
        result: dict[str, Any] = speed(episodes=episodes, seed=seed)
        if landscape:
            result["landscape"] = landscape_figures(controllers, seed=seed, progress=not json_out)
        if json_out:
            typer.echo(json.dumps(result))
        else:
            _print(result)


def speed(*, episodes: int, seed: int = 0) -> dict[str, Any]:
    """Time ``episodes`` episodes on the nominal robot (a reference gait, then random controllers).

    Returns:
        ``{"episode_wall_s_p50", "episode_wall_s_p90", "episode_wall_s_max", "real_time_factor"
        (episode length / wall p50), "n", "connect_s", "episode_s", "config_hash", "meets_target",
        "episode_cpu_s_p50", "real_time_factor_cpu", "load_avg_1min", "n_cpus"}``. The CPU-time figures
        (this process only) are what one idle core would give when the machine is shared: compare the
        load average with the number of CPUs.
    """
    import numpy as np

    from sim.config import SimConfig
    from sim.landscape import uniform_controllers
    from sim.rollout import SimEvaluator

    config = SimConfig()
    ctrls = uniform_controllers(episodes, np.random.default_rng(seed))
    ctrls[0] = [30.0, np.pi, 0.05, 0.05, 0.05, 0.05, 1.0, 1.0]  # a walking tripod gait
    t0 = time.perf_counter()
    evaluator = SimEvaluator(config)
    connect_s = time.perf_counter() - t0
    walls, cpus = [], []
    load_before = os.getloadavg()[0]
    try:
        for ctrl in ctrls:
            c0 = time.process_time()
            walls.append(evaluator.evaluate((1.0, 1.0, 1.0), ctrl).wall_s)
            cpus.append(time.process_time() - c0)
    finally:
        evaluator.close()
    p50, p90 = (float(v) for v in np.percentile(walls, [50, 90]))
    cpu_p50 = float(np.median(cpus))
    rtf = config.episode_s / p50
    return {
        "episode_wall_s_p50": p50,
        "episode_wall_s_p90": p90,
        "episode_wall_s_max": float(max(walls)),
        "real_time_factor": rtf,
        "n": len(walls),
        "connect_s": connect_s,
        "episode_s": config.episode_s,
        "config_hash": config.config_hash(),
        "meets_target": rtf >= TARGET_REAL_TIME_FACTOR,
        "episode_cpu_s_p50": cpu_p50,
        "real_time_factor_cpu": config.episode_s / cpu_p50,
        "load_avg_1min": float(max(load_before, os.getloadavg()[0])),
        "n_cpus": os.cpu_count(),
    }


def landscape_figures(n_controllers: int, *, seed: int = 0, progress: bool = False) -> dict[str, Any]:
    """The landscape summary of :func:`sim.landscape.sample_landscape` on the default 3 morphologies."""
    from sim.landscape import sample_landscape

    def report(done: int, total: int) -> None:
        if done % 25 == 0 or done == total:
            print(
                f"\r  landscape: {done}/{total} episodes",
                end="" if done < total else "\n",
                file=sys.stderr,
                flush=True,
            )

    t0 = time.perf_counter()
    land = sample_landscape(
        n_controllers, seed=seed, n_sensitivity=min(5, n_controllers), progress=report if progress else None
    )
    summary = land.summary()
    summary["wall_s"] = time.perf_counter() - t0
    return summary


def _print(result: dict[str, Any]) -> None:
    ok = "yes" if result["meets_target"] else "NO"
    typer.echo(f"episodes timed         {result['n']}  ({result['episode_s']:.2f} s simulated each)")
    typer.echo(
        f"episode wall p50/p90   {result['episode_wall_s_p50']:.3f} s / {result['episode_wall_s_p90']:.3f} s"
    )
    typer.echo(
        f"real-time factor       {result['real_time_factor']:.0f}x  (target >= {TARGET_REAL_TIME_FACTOR:.0f}x: {ok})"
    )
    typer.echo(
        f"episode CPU time p50   {result['episode_cpu_s_p50']:.3f} s  ({result['real_time_factor_cpu']:.0f}x real time on one core)"
    )
    typer.echo(f"load average (1 min)   {result['load_avg_1min']:.1f} on {result['n_cpus']} CPUs")
    typer.echo(f"client connect         {result['connect_s'] * 1000:.0f} ms")
    typer.echo(f"config hash            {result['config_hash']}")
    land = result.get("landscape")
    if not land:
        return
    typer.echo(
        f"\nlandscape: {land['n_controllers']} random controllers x {land['n_morphologies']} morphologies"
    )
    typer.echo("  morphology          p10     p50     p90     max   >0    ~0   sat  fell")
    for m in land["morphologies"]:
        name = ",".join(f"{v:.2f}" for v in m["morphology"])
        typer.echo(
            f"  {name:<16} {m['reward_p10']:7.2f} {m['reward_p50']:7.2f} {m['reward_p90']:7.2f} {m['reward_max']:7.2f}"
            f"  {m['frac_positive']:4.0%} {m['frac_near_zero']:4.0%} {m['frac_saturated']:4.0%} {m['frac_fell_over']:4.0%}"
        )
    if "top_sensitivity_m_median" in land["morphologies"][0]:
        typer.echo("  reward change of the 5 best controllers under a 1e-6 nudge (median / max, m):")
        for m in land["morphologies"]:
            name = ",".join(f"{v:.2f}" for v in m["morphology"])
            typer.echo(
                f"    {name:<16} {m['top_sensitivity_m_median']:.4f} / {m['top_sensitivity_m_max']:.4f}"
            )
    typer.echo(
        f"  distinct best controllers: {land['best_controllers_distinct']} of {land['n_morphologies']}"
    )
    typer.echo("  transplant loss % (rows = best controller of morphology i, columns = morphology j):")
    for row in land["transplant_loss_pct"]:
        typer.echo("    " + " ".join(f"{v:8.1f}" for v in row))
    typer.echo(
        f"  mean off-diagonal loss {land['transplant_loss_pct_mean']:.1f} %, worst {land['transplant_loss_pct_worst']:.1f} %"
    )
