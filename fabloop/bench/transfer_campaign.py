"""``fabloop bench transfer --wafers N``: the campaign-level figure of issue 15.

The robot-level run of :mod:`fabloop.bench.transfer` tunes fixed morphologies. Here each (reality,
seed) runs two whole campaigns of ``N`` wafers of ``--wafer-size`` robots with the morphology loop
of HPC-BBO (:func:`optimizer.propose_wafer`, docs/algorithm.md §2):

* **physical-only**: every robot tuned with ``--physical`` experiments against the reality alone;
* **sim prior**: every robot first pre-tuned with ``--simulated`` trials on the nominal simulator (the
  sim pass of a mixed-fidelity campaign, docs/runbook.md), then tuned with the same ``--physical``
  experiments by a search told those trials as simulated.

Both campaigns start from the same first wafer (the seed's initial design); every later wafer is
proposed from the robots' best *measured physical* rewards only, as a mixed-fidelity campaign whose
``results_fidelity`` is physical does: the simulated trials shape each robot's controller search,
never the morphology model. So the two campaigns part after wafer 1, and what is compared is "the
campaign's best after its wafers": the largest noise-free reward in the reality among every physical
experiment of the campaign so far, per wafer, median over seeds. Each robot's controller search is
the non-contextual one of the robot-level run (5 random start controllers, then the shipped search).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fabloop.bench.transfer import robot_search, run_tasks

#: A (morphology, controller) -> reward function: the nominal simulator, or a reality without noise.
Evaluate = Callable[[np.ndarray, np.ndarray], float]
ARMS = ("sim_prior", "physical_only")


@dataclass(frozen=True)
class CampaignSizes:
    """Sizes of one transfer campaign."""

    wafers: int
    wafer_size: int
    physical: int
    simulated: int


def _tune_robot(
    arm: str,
    morphology: np.ndarray,
    sizes: CampaignSizes,
    *,
    simulate: Evaluate,
    physical: Evaluate,
    noise: Callable[[np.random.Generator], float],
    key: list[int],
) -> dict[str, Any]:
    """One robot of a campaign: the arm's search, ``sizes.physical`` experiments against the reality."""
    record: dict[str, Any] = {"morphology": [float(v) for v in morphology]}
    if arm == "sim_prior":
        pre = robot_search(morphology, np.random.default_rng([*key, 1]))
        X_sim, y_sim = [], []
        for _ in range(sizes.simulated):
            x = np.asarray(pre.ask(), dtype=float)
            r = float(simulate(morphology, x))
            pre.tell(x, r)
            X_sim.append(x)
            y_sim.append(r)
        search = robot_search(morphology, np.random.default_rng([*key, 2]))
        search.tell(np.asarray(X_sim), np.asarray(y_sim), fidelity="simulated")
        record["sim_best"] = float(max(y_sim))
        noise_rng = np.random.default_rng([*key, 3])
    else:
        search = robot_search(morphology, np.random.default_rng([*key, 4]))
        noise_rng = np.random.default_rng([*key, 5])
    measured, true = [], []
    for _ in range(sizes.physical):
        x = np.asarray(search.ask(), dtype=float)
        clean = float(physical(morphology, x))
        y = clean + noise(noise_rng)
        search.tell(x, y)
        measured.append(y)
        true.append(clean)
    record |= {"measured": measured, "true": true, "correlation": search.correlation}
    return record


def run_campaign(
    arm: str,
    sizes: CampaignSizes,
    *,
    seed: int,
    simulate: Evaluate,
    physical: Evaluate,
    noise: Callable[[np.random.Generator], float],
) -> dict[str, Any]:
    """One campaign of ``arm``: wafer by wafer, morphologies from the measured physical bests.

    Returns:
        ``{"arm", "wafers": [[robot, ...], ...], "best_after_wafer": [...]}``; a robot holds its
        morphology, measured and noise-free physical rewards, learned correlation and (sim prior) its
        pre-tune's best simulated reward.
    """
    from optimizer import PAPER_MORPHOLOGY_SPACE, propose_wafer

    if arm not in ARMS:
        raise ValueError(f"arm is one of {ARMS}, got {arm!r}")
    X_done: list[list[float]] = []
    y_done: list[float] = []
    wafers: list[list[dict[str, Any]]] = []
    best_true = -np.inf
    best_after: list[float] = []
    for w in range(sizes.wafers):
        morphologies = propose_wafer(
            space=PAPER_MORPHOLOGY_SPACE,
            X_done=np.asarray(X_done) if X_done else None,
            y_done=np.asarray(y_done) if y_done else None,
            K=sizes.wafer_size,
            rng=np.random.default_rng([seed, 11, w]),  # the same stream in both arms
        )
        robots = []
        for slot, morphology in enumerate(morphologies):
            robot = _tune_robot(
                arm,
                np.asarray(morphology, dtype=float),
                sizes,
                simulate=simulate,
                physical=physical,
                noise=noise,
                key=[seed, w, slot],
            )
            robot |= {"wafer": w + 1, "slot": slot}
            robots.append(robot)
            X_done.append(robot["morphology"])
            y_done.append(max(robot["measured"]))  # the robot's best reward: physical, as measured
            best_true = max(best_true, max(robot["true"]))
        wafers.append(robots)
        best_after.append(float(best_true))
    return {"arm": arm, "wafers": wafers, "best_after_wafer": best_after}


def run_task(
    reality_name: str, seed: int, sizes: CampaignSizes, n_control_steps: int | None
) -> dict[str, Any]:
    """Both campaigns of one (reality, seed) against the PyBullet hexapod."""
    from fabloop._threads import pin_threads

    pin_threads(1)
    from sim.config import SimConfig
    from sim.reality import RealityEvaluator
    from sim.rollout import SimEvaluator

    base = SimConfig() if n_control_steps is None else SimConfig(n_control_steps=n_control_steps)
    t0 = time.perf_counter()
    with SimEvaluator(base) as sim, RealityEvaluator(reality_name, base) as reality:

        def simulate(m: np.ndarray, x: np.ndarray) -> float:
            return float(sim.evaluate(list(m), list(x)).reward)

        def physical(m: np.ndarray, x: np.ndarray) -> float:
            return float(reality.evaluate_noise_free(list(m), list(x)).reward)

        campaigns = {
            arm: run_campaign(
                arm, sizes, seed=seed, simulate=simulate, physical=physical, noise=reality.noise
            )
            for arm in ARMS
        }
    return {
        "reality": reality_name,
        "seed": seed,
        "campaigns": campaigns,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def summarise(
    tasks: list[dict[str, Any]], realities: tuple[str, ...], sizes: CampaignSizes
) -> dict[str, Any]:
    """Per reality and arm: the campaign's best after each wafer (median over seeds, and per seed)."""
    out: dict[str, Any] = {}
    for name in realities:
        mine = [t for t in tasks if t["reality"] == name]
        arms: dict[str, Any] = {}
        for arm in ARMS:
            per_seed = [t["campaigns"][arm]["best_after_wafer"] for t in mine]
            robot_bests = [[max(r["true"]) for r in t["campaigns"][arm]["wafers"][-1]] for t in mine]
            arms[arm] = {
                "best_after_wafer": [float(np.median([s[w] for s in per_seed])) for w in range(sizes.wafers)],
                "last_wafer_robot_median": float(np.median([np.median(b) for b in robot_bests])),
                "per_seed": per_seed,
            }
        out[name] = arms
    return out


def run(
    realities: tuple[str, ...],
    seeds: int,
    sizes: CampaignSizes,
    *,
    preset: str,
    n_control_steps: int | None,
    jobs: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Every (reality, seed) pair of campaigns, then the summary."""
    t0 = time.perf_counter()
    work = [(name, seed, sizes, n_control_steps) for name in realities for seed in range(seeds)]
    tasks = run_tasks(run_task, work, jobs=jobs, progress=progress)
    return {
        "benchmark": "transfer-campaign",
        "preset": preset,
        "realities": list(realities),
        "seeds": seeds,
        "wafers": sizes.wafers,
        "wafer_size": sizes.wafer_size,
        "physical": sizes.physical,
        "simulated": sizes.simulated,
        "n_control_steps": n_control_steps,
        "summary": summarise(tasks, realities, sizes),
        "tasks": tasks,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def report(r: dict[str, Any]) -> str:
    """The summary as a markdown table (medians over seeds)."""
    n = r["wafers"]
    lines = [
        f"fabloop bench transfer --wafers {n} --preset {r['preset']}: {r['seeds']} seeds, campaigns of "
        f"{n} wafers x {r['wafer_size']} robots, {r['physical']} physical experiments per robot, sim "
        f"pre-tune {r['simulated']} trials (sim prior arm)",
        "",
        "| reality | arm | campaign best after wafer "
        + " / ".join(str(w + 1) for w in range(n))
        + " (m) | last wafer's median robot (m) | physical experiments | simulated trials |",
        "|---|---|---|---:|---:|---:|",
    ]
    robots = n * r["wafer_size"]
    for name, arms in r["summary"].items():
        for arm in ARMS:
            a = arms[arm]
            bests = " / ".join(f"{v:.1f}" for v in a["best_after_wafer"])
            sim = robots * r["simulated"] if arm == "sim_prior" else 0
            lines.append(
                f"| {name} | {arm.replace('_', ' ')} | {bests} | {a['last_wafer_robot_median']:.1f} | "
                f"{robots * r['physical']} | {sim} |"
            )
    return "\n".join(lines)


def plot(r: dict[str, Any], path: Any) -> None:
    """The campaign's best after each wafer, one panel per reality: each seed's campaign as a thin line,
    the median over seeds as a thick one, per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(r["summary"])
    fig, axes = plt.subplots(1, len(names), figsize=(max(7.0, 5.5 * len(names)), 4.6), squeeze=False)
    colours = {"sim_prior": "tab:blue", "physical_only": "tab:orange"}
    wafers = np.arange(1, r["wafers"] + 1)
    for ax, name in zip(axes[0], names, strict=True):
        for arm in ARMS:
            a = r["summary"][name][arm]
            for seed_curve in a["per_seed"]:
                ax.plot(wafers, seed_curve, color=colours[arm], alpha=0.25, lw=1)
            ax.plot(
                wafers,
                a["best_after_wafer"],
                color=colours[arm],
                lw=2.5,
                marker="o",
                label=f"{arm.replace('_', ' ')} (median of {len(a['per_seed'])} seeds)",
            )
        ax.set_title(f"reality: {name}")
        ax.set_xlabel("wafers")
        ax.set_xticks(wafers)
        ax.set_ylabel("campaign's best physical reward (m, noise-free)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(
        f"{r['wafer_size']} robots per wafer, {r['physical']} physical experiments per robot\n"
        f"sim prior: {r['simulated']} simulated trials of each robot first",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
