"""``fabloop bench transfer``: does a simulated pre-tune cut a robot's physical experiments? (issue 15)

No real robot here, so "physical" is a reality of :mod:`sim.reality`: the hexapod with physics the
search never sees and a noisy reward. For each reality and seed, ``--robots`` morphologies are drawn
uniformly from the paper's morphology space (the same ones in every reality), and each robot's
controller is tuned twice against that reality, with ``--physical`` experiments each:

* **physical-only**: a :class:`optimizer.ControllerSearch` of this robot alone (non-contextual, 5
  random start controllers, then the shipped search);
* **sim prior**: first a simulated pre-tune of the same robot (``--simulated`` trials of its own
  search on the nominal simulator, what a sim worker does while the stand is busy), then a search told
  those trials as simulated (docs/algorithm.md §9: the cross-fidelity model, its first physical trial
  the pre-tune's best controller), run against the reality.

The searches pick from the *measured* rewards (with the reality's noise); the figures use each
controller's noise-free reward in that reality (the reality run once more without noise is not needed:
the noise is additive, so the measured reward minus its draw). Per robot: the physical experiments
until the first controller reaching 90 % of the robot's best known physical reward (the best over
both arms; robots whose best is not positive are left out of that figure), and the best after 5, 10
and 20 experiments (running maximum); per run, the best robot after its experiments. Medians over
seeds (of the per-seed medians over robots), both arms in one run on the same morphologies and seeds.

This is a robot-level measurement: the morphologies are fixed, not proposed wafer by wafer, so "the
campaign's best" here is the best of the run's robots. With ``--wafers N`` the benchmark runs whole
campaigns instead, with the morphology loop (:mod:`fabloop.bench.transfer_campaign`).
"""

from __future__ import annotations

import contextlib
import functools
import json
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import typer

#: Experiments after which the running best is reported.
BEST_AFTER = (5, 10, 20)
#: Share of a robot's best known physical reward that counts as reached.
REACH = 0.9
#: Random start controllers of each search.
N_INIT = 5


@dataclass(frozen=True)
class Preset:
    """Sizes of a transfer run."""

    realities: tuple[str, ...]
    seeds: int
    robots: int
    physical: int
    simulated: int
    #: Control steps of an episode (``None``: the simulator's default 401, 20.05 s).
    n_control_steps: int | None = None
    #: Robots per wafer of a campaign run (``--wafers``).
    wafer_size: int = 5


PRESETS = {
    "quick": Preset(
        ("moderate",), seeds=1, robots=1, physical=4, simulated=4, n_control_steps=20, wafer_size=2
    ),
    # 50 physical experiments per robot: the paper's budget. With 20, most physical-only robots never
    # reached 90 % of their best known (counted as 21), so that arm's figure was the cap, not the arm.
    "reduced": Preset(("moderate", "large"), seeds=5, robots=2, physical=50, simulated=30),
    "full": Preset(("mild", "moderate", "large"), seeds=5, robots=3, physical=50, simulated=40),
}


def register(app: typer.Typer) -> None:
    """Add ``fabloop bench transfer`` to ``fabloop bench``."""

    @app.command("transfer")
    def transfer_bench(
        preset: str = typer.Option("reduced", "--preset", help="quick, reduced or full."),
        realities: str = typer.Option("", "--realities", help="Comma-separated, overriding the preset's."),
        seeds: int = typer.Option(0, "--seeds", min=0, help="Seeds (0: the preset's)."),
        jobs: int = typer.Option(1, "--jobs", min=1, max=8, help="Processes (one (reality, seed) each)."),
        wafers: int = typer.Option(
            0,
            "--wafers",
            min=0,
            max=50,
            help="0: the robot-level run; N: two campaigns of N wafers per (reality, seed), with the "
            "morphology loop, with and without the sim pre-tune.",
        ),
        wafer_size: int = typer.Option(0, "--wafer-size", min=0, max=20, help="Robots per wafer (0: 5)."),
        physical: int = typer.Option(
            0, "--physical", min=0, max=200, help="Physical experiments per robot (0: the preset's)."
        ),
        simulated: int = typer.Option(
            0, "--simulated", min=0, max=200, help="Sim pre-tune trials per robot (0: the preset's)."
        ),
        out: Path | None = typer.Option(None, "--out", help="Write summary.json and table.md here."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
    ) -> None:
        """Physical experiments per robot with and without a simulated pre-tune, per reality."""
        from sim.reality import REALITIES

        if preset not in PRESETS:
            raise typer.BadParameter(f"--preset is one of {', '.join(PRESETS)}")
        p = PRESETS[preset]
        names = tuple(n.strip() for n in realities.split(",") if n.strip()) or p.realities
        unknown = [n for n in names if n not in REALITIES]
        if unknown:
            raise typer.BadParameter(f"unknown reality {unknown[0]!r}; one of {', '.join(REALITIES)}")
        p = Preset(
            names,
            seeds or p.seeds,
            p.robots,
            physical or p.physical,
            simulated or p.simulated,
            p.n_control_steps,
            wafer_size or p.wafer_size,
        )
        if wafers:
            from fabloop.bench import transfer_campaign as campaign

            sizes = campaign.CampaignSizes(wafers, p.wafer_size, p.physical, p.simulated)
            result = campaign.run(
                names,
                p.seeds,
                sizes,
                preset=preset,
                n_control_steps=p.n_control_steps,
                jobs=jobs,
                progress=not json_out,
            )
            text = campaign.report(result)
        else:
            result = run(p, preset=preset, jobs=jobs, progress=not json_out)
            text = report(result)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            (out / "summary.json").write_text(json.dumps(result, indent=1))
            (out / "table.md").write_text(text + "\n")
            if wafers:
                campaign.plot(result, out / "campaign_best.png")
        typer.echo(json.dumps(result) if json_out else text)


# ----------------------------------------------------------------------------- one task


def robot_search(morphology: np.ndarray, rng: np.random.Generator) -> Any:
    """The controller search of every robot of a transfer run (non-contextual, ``N_INIT`` random starts)."""
    from optimizer import PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE, ControllerSearch

    return ControllerSearch(
        controller_space=PAPER_CONTROLLER_SPACE,
        morphology_space=PAPER_MORPHOLOGY_SPACE,
        morphology=morphology,
        contextual=False,
        n_init=N_INIT,
        rng=rng,
    )


def _tune_physical(
    search: Any, morphology: np.ndarray, reality: Any, n: int, noise_rng: np.random.Generator
) -> dict[str, Any]:
    """``n`` experiments of ``search`` against the reality: measured and noise-free rewards."""
    measured, true = [], []
    for _ in range(n):
        x = np.asarray(search.ask(), dtype=float)
        clean = float(reality.evaluate_noise_free(list(morphology), list(x)).reward)
        y = clean + reality.noise(noise_rng)
        search.tell(x, y)
        measured.append(y)
        true.append(clean)
    return {"measured": measured, "true": true, "correlation": search.correlation}


def _pretune(search: Any, morphology: np.ndarray, sim: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` simulated trials of ``search`` on the nominal simulator (a sim worker's pass)."""
    X, y = [], []
    for _ in range(n):
        x = np.asarray(search.ask(), dtype=float)
        r = float(sim.evaluate(list(morphology), list(x)).reward)
        search.tell(x, r)
        X.append(x)
        y.append(r)
    return np.asarray(X), np.asarray(y)


def run_task(reality_name: str, seed: int, p: Preset) -> dict[str, Any]:
    """One (reality, seed): every robot's two arms."""
    from fabloop._threads import pin_threads

    pin_threads(1)
    from optimizer import PAPER_MORPHOLOGY_SPACE
    from sim.config import SimConfig
    from sim.reality import RealityEvaluator
    from sim.rollout import SimEvaluator

    base = SimConfig() if p.n_control_steps is None else SimConfig(n_control_steps=p.n_control_steps)
    t0 = time.perf_counter()
    robots = []
    with SimEvaluator(base) as sim, RealityEvaluator(reality_name, base) as reality:
        morph_rng = np.random.default_rng([seed, 7])  # the same morphologies in every reality
        for r in range(p.robots):
            morphology = PAPER_MORPHOLOGY_SPACE.from_unit(morph_rng.random(PAPER_MORPHOLOGY_SPACE.dim))
            X_sim, y_sim = _pretune(
                robot_search(morphology, np.random.default_rng([seed, r, 1])), morphology, sim, p.simulated
            )
            prior = robot_search(morphology, np.random.default_rng([seed, r, 2]))
            prior.tell(X_sim, y_sim, fidelity="simulated")
            arms = {
                "sim_prior": _tune_physical(
                    prior, morphology, reality, p.physical, np.random.default_rng([seed, r, 3])
                ),
                "physical_only": _tune_physical(
                    robot_search(morphology, np.random.default_rng([seed, r, 4])),
                    morphology,
                    reality,
                    p.physical,
                    np.random.default_rng([seed, r, 5]),
                ),
            }
            robots.append(
                {
                    "robot": r,
                    "morphology": [float(v) for v in morphology],
                    "sim_best": float(y_sim.max()),
                    "arms": arms,
                }
            )
    return {
        "reality": reality_name,
        "seed": seed,
        "robots": robots,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


# ----------------------------------------------------------------------------- figures


def _robot_figures(robot: dict[str, Any], physical: int) -> dict[str, dict[str, Any]]:
    best_known = max(max(a["true"]) for a in robot["arms"].values())
    out = {}
    for arm, a in robot["arms"].items():
        running = np.maximum.accumulate(np.asarray(a["true"]))
        figures: dict[str, Any] = {
            f"best_after_{k}": float(running[min(k, physical) - 1]) for k in BEST_AFTER
        }
        figures["best"] = float(running[-1])
        figures["correlation"] = a.get("correlation")
        if best_known > 0:
            hit = np.flatnonzero(np.asarray(a["true"]) >= REACH * best_known)
            figures["to_90pct"] = int(hit[0]) + 1 if hit.size else physical + 1  # +1: not reached
        else:
            figures["to_90pct"] = None
        out[arm] = figures
    return out


def _median(values: list[float | None]) -> float | None:
    vs = [v for v in values if v is not None]
    return float(np.median(vs)) if vs else None


def summarise(tasks: list[dict[str, Any]], p: Preset) -> dict[str, Any]:
    """Per reality and arm: medians over seeds of the per-seed medians over robots."""
    out: dict[str, Any] = {}
    for name in p.realities:
        per_arm: dict[str, dict[str, list[float | None]]] = {}
        for task in (t for t in tasks if t["reality"] == name):
            figs = [_robot_figures(r, p.physical) for r in task["robots"]]
            for arm in ("sim_prior", "physical_only"):
                acc = per_arm.setdefault(arm, {})
                keys = [f"best_after_{k}" for k in BEST_AFTER] + ["to_90pct", "correlation"]
                for key in keys:
                    acc.setdefault(key, []).append(_median([f[arm][key] for f in figs]))
                acc.setdefault("campaign_best", []).append(max(f[arm]["best"] for f in figs))
        out[name] = {
            arm: {key: _median(vals) for key, vals in acc.items()} | {"per_seed": acc}
            for arm, acc in per_arm.items()
        }
        pr, po = out[name].get("sim_prior", {}), out[name].get("physical_only", {})
        if pr.get("to_90pct") and po.get("to_90pct"):
            out[name]["to_90pct_ratio"] = round(pr["to_90pct"] / po["to_90pct"], 3)
    return out


def run_tasks(
    task: Callable[..., dict[str, Any]], work: list[tuple[Any, ...]], *, jobs: int, progress: bool
) -> list[dict[str, Any]]:
    """``task(*w)`` for every ``w`` of ``work`` (in ``jobs`` spawned processes when ``jobs`` > 1), in
    order; with ``progress``, one line per finished (reality, seed) on stderr."""
    tasks: list[dict[str, Any]] = []
    with contextlib.ExitStack() as stack:
        if jobs == 1:
            results: Iterable[dict[str, Any]] = (task(*w) for w in work)
        else:
            pool = stack.enter_context(multiprocessing.get_context("spawn").Pool(jobs))
            results = pool.imap(functools.partial(_unpacked, task), work)
        for result in results:
            tasks.append(result)
            if progress:
                print(
                    f"{result['reality']} seed {result['seed']}: {result['wall_s']} s",
                    file=sys.stderr,
                    flush=True,
                )
    return tasks


def _unpacked(task: Callable[..., dict[str, Any]], args: tuple[Any, ...]) -> dict[str, Any]:
    return task(*args)


def run(p: Preset, *, preset: str, jobs: int = 1, progress: bool = True) -> dict[str, Any]:
    """Every (reality, seed) task, then the summary."""
    t0 = time.perf_counter()
    work = [(name, seed, p) for name in p.realities for seed in range(p.seeds)]
    tasks = run_tasks(run_task, work, jobs=jobs, progress=progress)
    return {
        "benchmark": "transfer",
        "preset": preset,
        "realities": list(p.realities),
        "seeds": p.seeds,
        "robots": p.robots,
        "physical": p.physical,
        "simulated": p.simulated,
        "n_control_steps": p.n_control_steps,
        "reach": REACH,
        "summary": summarise(tasks, p),
        "tasks": tasks,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def _fmt(v: Any, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def report(r: dict[str, Any]) -> str:
    """The summary as a markdown table (medians over seeds)."""
    lines = [
        f"fabloop bench transfer --preset {r['preset']}: {r['seeds']} seeds x {r['robots']} robots, "
        f"{r['physical']} physical experiments per robot and arm, sim pre-tune {r['simulated']} trials",
        "",
        "| reality | arm | experiments to 90 % | best after 5 / 10 / 20 (m) | best robot (m) | learned rho |",
        "|---|---|---:|---|---:|---:|",
    ]
    for name, arms in r["summary"].items():
        for arm in ("sim_prior", "physical_only"):
            a = arms.get(arm)
            if not a:
                continue
            bests = " / ".join(_fmt(a.get(f"best_after_{k}")) for k in BEST_AFTER)
            lines.append(
                f"| {name} | {arm.replace('_', ' ')} | {_fmt(a.get('to_90pct'))} | {bests} | "
                f"{_fmt(a.get('campaign_best'))} | {_fmt(a.get('correlation'), '.2f')} |"
            )
        if "to_90pct_ratio" in arms:
            lines.append(f"| {name} | ratio prior / physical-only | {arms['to_90pct_ratio']:.2f} | | | |")
    return "\n".join(lines)
