"""Results of a finished campaign: export files, best-so-far curves (PNG), a summary and a Markdown report.

Everything is read back through the staff API (the same data a lab would export), never from process
memory, so the files describe what the database holds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class CampaignData:
    """What the report needs, fetched once from the API."""

    campaign: dict[str, Any]
    wafers: list[dict[str, Any]]
    trials: list[dict[str, Any]]


def fetch(api: Callable[..., Any], campaign_id: int) -> CampaignData:
    """Read the campaign, its wafers and every trial (paginated) through ``api(method, path, **kw)``."""
    campaign = api("GET", f"/campaigns/{campaign_id}")
    wafers = api("GET", f"/campaigns/{campaign_id}/wafers")["items"]
    trials: list[dict[str, Any]] = []
    after = 0
    while True:
        page = api("GET", f"/campaigns/{campaign_id}/trials", params={"after": after, "limit": 1000})
        trials.extend(page["items"])
        if len(page["items"]) < 1000 or page.get("next_cursor") in (None, after):
            break
        after = page["next_cursor"]
    return CampaignData(campaign=campaign, wafers=wafers, trials=trials)


def best_per_wafer(data: CampaignData) -> list[dict[str, Any]]:
    """Per wafer (fabrication cycle): its best robot's reward and the campaign's best so far."""
    rows = []
    best_so_far = -math.inf
    for wafer in sorted(data.wafers, key=lambda w: w["index"]):
        rewards = [r["best_reward"] for r in wafer["robots"] if r.get("best_reward") is not None]
        best = max(rewards) if rewards else None
        if best is not None:
            best_so_far = max(best_so_far, best)
        rows.append(
            {
                "cycle": wafer["index"] + 1,
                "wafer_id": wafer["id"],
                "status": wafer["status"],
                "robots_done": sum(r["status"] == "done" for r in wafer["robots"]),
                "robots": len(wafer["robots"]),
                "best_reward": best,
                "best_so_far": best_so_far if math.isfinite(best_so_far) else None,
            }
        )
    return rows


def best_so_far_by_trial(data: CampaignData) -> list[float]:
    """Running maximum of the trials' rewards in the order the server stored them."""
    out: list[float] = []
    best = -math.inf
    for t in sorted(data.trials, key=lambda t: t["id"]):
        best = max(best, float(t["reward"]))
        out.append(best)
    return out


def _ts(value: str | None) -> float | None:
    """An API timestamp (ISO 8601) as seconds since the epoch."""
    if value is None:
        return None
    from datetime import UTC, datetime

    t = datetime.fromisoformat(value.replace("Z", "+00:00"))
    return (t if t.tzinfo else t.replace(tzinfo=UTC)).timestamp()


def timing(data: CampaignData) -> dict[str, Any]:
    """Wall-clock figures from the database's timestamps (independent of the process that ran it).

    ``wall_s`` runs from the campaign's creation to its completion (or to its last stored trial when it
    is not complete); ``wafer_s`` are the wafers' durations (proposal to completion); when wafers are
    left, ``extrapolated_total_s`` adds the mean duration of the completed wafers for each of them.
    """
    created = _ts(data.campaign["created_at"]) or 0.0
    last_trial = max((_ts(t["created_at"]) or 0.0 for t in data.trials), default=created)
    end = _ts(data.campaign.get("completed_at")) or last_trial
    done = [w for w in sorted(data.wafers, key=lambda w: w["index"]) if w.get("completed_at")]
    wafer_s = [(_ts(w["completed_at"]) or 0.0) - (_ts(w["proposed_at"]) or 0.0) for w in done]
    wall = end - created
    out: dict[str, Any] = {
        "wall_s": round(wall, 1),
        "trials_per_min": round(60 * len(data.trials) / wall, 2) if wall > 0 else None,
        "wafer_s": [round(x, 1) for x in wafer_s],
        "mean_wafer_s": round(sum(wafer_s) / len(wafer_s), 1) if wafer_s else None,
    }
    left = data.campaign["wafer_budget"] - len(done)
    if left > 0 and wafer_s:
        out["wafers_left"] = left
        out["extrapolated_total_s"] = round(wall + left * sum(wafer_s) / len(wafer_s), 1)
    return out


def named(space: list[dict[str, Any]], values: list[float] | None) -> dict[str, float] | None:
    """``{parameter name: value}`` of a vector in a space's order."""
    if values is None:
        return None
    return {p["name"]: float(v) for p, v in zip(space, values)}


def best_robot(data: CampaignData) -> dict[str, Any] | None:
    """The campaign's best robot with named morphology and controller, and the wafer it came from."""
    best = data.campaign.get("best")
    if not best:
        return None
    cycle = next(
        (w["index"] + 1 for w in data.wafers for r in w["robots"] if r["id"] == best["robot_id"]), None
    )
    return {
        "robot_id": best["robot_id"],
        "cycle": cycle,
        "reward": best["reward"],
        "morphology": named(data.campaign["morphology_space"], best["morphology"]),
        "controller": named(data.campaign["controller_space"], best.get("controller")),
    }


def plot_best_so_far(data: CampaignData, path: Path, *, title: str) -> Path:
    """PNG with two panels: best-so-far reward vs fabrication cycles and vs controller experiments."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_wafer = best_per_wafer(data)
    cycles = [r["cycle"] for r in per_wafer if r["best_so_far"] is not None]
    best = [r["best_so_far"] for r in per_wafer if r["best_so_far"] is not None]
    wafer_best = [(r["cycle"], r["best_reward"]) for r in per_wafer if r["best_reward"] is not None]
    by_trial = best_so_far_by_trial(data)

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    from matplotlib.ticker import MaxNLocator

    ax1.plot(cycles, best, "-", drawstyle="steps-post", color="C0", lw=2, label="best so far")
    ax1.xaxis.set_major_locator(MaxNLocator(integer=True))
    if wafer_best:
        ax1.plot(*zip(*wafer_best), "o", color="C1", ms=5, label="best robot of the wafer")
    ax1.set_xlabel(f"fabrication cycles (wafers of {data.campaign['wafer_capacity']})")
    ax1.set_ylabel("best robot reward")
    ax1.grid(alpha=0.3)
    ax1.legend(loc="lower right")
    ax2.plot(range(1, len(by_trial) + 1), by_trial, color="C0", lw=1.5)
    ax2.set_xlabel("controller experiments (trials)")
    ax2.set_ylabel("best reward so far")
    ax2.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def attach_best_gait(
    api: Callable[..., Any], data: CampaignData, path: Path, *, n_control_steps: int | None = None
) -> Path | None:
    """Render the best robot's gait (GIF, PyBullet CPU renderer) and attach it to the robot for the dashboard.

    Returns:
        The GIF's path, or ``None`` when the campaign has no best robot yet or the upload is refused
        (the dashboard then shows its placeholder; the results are still written).
    """
    import base64

    import httpx

    from sim.config import SimConfig
    from sim.render import render_gif

    best = data.campaign.get("best")
    if not best or not best.get("controller"):
        return None
    config = SimConfig() if not n_control_steps else SimConfig(n_control_steps=int(n_control_steps))
    render_gif(
        best["morphology"],
        best["controller"],
        path,
        config,
        duration_s=min(4.0, config.n_control_steps * 0.05),
    )
    body = {"media_type": "image/gif", "data_base64": base64.b64encode(path.read_bytes()).decode("ascii")}
    try:
        api("PUT", f"/robots/{best['robot_id']}/gait", json=body)
    except httpx.HTTPStatusError:
        return None
    return path


def write_results(
    api: Callable[..., Any],
    campaign_id: int,
    out_dir: Path,
    *,
    title: str,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``export.json``, ``robots.csv``, ``trials.csv``, ``best_so_far.png`` and ``summary.json``.

    Returns:
        The summary (also written to ``summary.json``).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    data = fetch(api, campaign_id)
    export = api("GET", f"/campaigns/{campaign_id}/export", params={"format": "json"})
    (out_dir / "export.json").write_text(export if isinstance(export, str) else json.dumps(export, indent=1))
    for level in ("robots", "trials"):
        csv = api("GET", f"/campaigns/{campaign_id}/export", params={"format": "csv", "level": level})
        (out_dir / f"{level}.csv").write_text(csv if isinstance(csv, str) else json.dumps(csv))
    plot = plot_best_so_far(data, out_dir / "best_so_far.png", title=title)
    gait = attach_best_gait(
        api, data, out_dir / "best_gait.gif", n_control_steps=(extra or {}).get("sim_steps")
    )
    summary = {
        "campaign_id": campaign_id,
        "name": data.campaign["name"],
        "strategy": data.campaign["strategy"],
        "status": data.campaign["status"],
        "wafer_capacity": data.campaign["wafer_capacity"],
        "wafer_budget": data.campaign["wafer_budget"],
        "trials_per_robot": data.campaign["trials_per_robot"],
        "counts": data.campaign["counts"],
        "n_trials": len(data.trials),
        "best_robot": best_robot(data),
        "per_wafer": best_per_wafer(data),
        "timing": timing(data),
        "files": {
            "export": str(out_dir / "export.json"),
            "robots_csv": str(out_dir / "robots.csv"),
            "trials_csv": str(out_dir / "trials.csv"),
            "plot": str(plot),
            "gait": None if gait is None else str(gait),
        },
        **{k: v for k, v in (extra or {}).items() if k != "timing"},
    }
    summary["timing"].update((extra or {}).get("timing", {}))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _fmt(v: float | None, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def markdown_report(summary: dict[str, Any], *, command: str, plot_name: str = "best_so_far.png") -> str:
    """A results report (the paper-scale run's README) from a :func:`write_results` summary."""
    t = summary.get("timing", {})
    best = summary.get("best_robot") or {}
    lines = [
        f"# Campaign results: {summary['name']} ({summary['strategy']}, {summary['wafer_budget']} wafers × "
        f"{summary['wafer_capacity']} robots × {summary['trials_per_robot']} trials, through the service)",
        "",
        f"Command: `{command}`",
        "",
        "## Setup",
        "",
        f"- Strategy `{summary['strategy']}`, {summary['wafer_budget']} wafers × {summary['wafer_capacity']} "
        f"robots × {summary['trials_per_robot']} controller trials per robot "
        f"(episodes of {summary.get('sim_steps') or 401} control steps = "
        f"{(summary.get('sim_steps') or 401) * 0.05:.2f} s simulated).",
        f"- One server process on SQLite, {summary.get('n_workers', 2)} `fabloop worker` processes "
        "(sim evaluator, one robot each at a time) on the same machine, over HTTP; auto-fabricated wafers.",
        f"- Machine: {summary.get('machine', '')}",
        "",
        "## Timing",
        "",
        f"- Status: **{summary['status']}**; wafers complete {sum(w['status'] == 'complete' for w in summary['per_wafer'])}"
        f"/{summary['wafer_budget']}; trials stored {summary['n_trials']}.",
        f"- Wall time: **{t.get('wall_s', 0) / 60:.1f} min** ({t.get('wall_s', 0):.0f} s) from campaign creation "
        f"to {'completion' if summary['status'] == 'complete' else 'the last stored trial'}; "
        f"{t.get('trials_per_min') or 0:.1f} trials/min overall.",
        f"- Wafer durations (proposal to completion): mean {_fmt(t.get('mean_wafer_s'), 0)} s, "
        f"min {_fmt(min(t.get('wafer_s') or [0]), 0)} s, max {_fmt(max(t.get('wafer_s') or [0]), 0)} s.",
        f"- Mean episode wall time in the workers: {_fmt(t.get('mean_episode_s'), 2)} s.",
        *(
            [
                f"- Not complete: {t['wafers_left']} wafers left; at the measured mean wafer duration the whole "
                f"campaign would take **{t['extrapolated_total_s'] / 60:.0f} min** (extrapolated)."
            ]
            if t.get("extrapolated_total_s")
            else []
        ),
        "",
        "## Best robot",
        "",
        f"- Robot {best.get('robot_id')} (wafer/cycle {best.get('cycle')}), reward **{_fmt(best.get('reward'))}**.",
        f"- Morphology: {json.dumps({k: round(v, 4) for k, v in (best.get('morphology') or {}).items()})}",
        f"- Controller: {json.dumps({k: round(v, 4) for k, v in (best.get('controller') or {}).items()})}",
        "",
        "## Best reward per wafer (fabrication cycle)",
        "",
        "| cycle | status | robots done | best robot of the wafer | best so far |",
        "|---:|---|---:|---:|---:|",
    ]
    for w in summary["per_wafer"]:
        lines.append(
            f"| {w['cycle']} | {w['status']} | {w['robots_done']}/{w['robots']} | "
            f"{_fmt(w['best_reward'])} | {_fmt(w['best_so_far'])} |"
        )
    lines += ["", f"![best so far vs cycles]({plot_name})", ""]
    if summary.get("notes"):
        lines += ["## Notes", "", *[f"- {n}" for n in summary["notes"]], ""]
    return "\n".join(lines)
