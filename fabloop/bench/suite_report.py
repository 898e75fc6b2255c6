"""Metrics, summary, markdown table and figures of the benchmark suite.

Definitions (also written into ``summary.json``):

normalised regret at a budget
    ``(f* - best) / (f* - f_med)``: ``best`` is the largest noise-free value ``f`` among the first
    ``budget`` experiments of the run (the points the method evaluated, whatever it observed), ``f*``
    the family's known maximum and ``f_med`` the median of ``f`` over 20 000 uniform points of the box
    (:meth:`~fabloop.bench.suite_functions.TestFunction.median_value`). 0 is the optimum found; 1 is
    no better than a typical random point. Budgets are ``w x wafer_size x trials`` experiments for
    ``w = 1..n_wafers`` ("after wafer w"), the same for every method (a contextual run's extra random
    start-up experiments fall past the last budget).
share on a bound
    Among the controller coordinates proposed in the first ``budget`` experiments (unit cube), the
    share within :data:`BOUND_TOL` of 0 or 1. The morphology share is the same over the robots'
    morphologies.
share of near-duplicates
    Among the first ``budget`` experiments, the share whose controller (unit cube) lies within
    Euclidean distance :data:`DUPLICATE_RADIUS` of an earlier controller proposed *for the same robot*.

Per family, method and budget the summary gives the median (and quartiles) of the regret over seeds
and the mean of the shares over seeds (every seed makes the same number of experiments, so this is the
pooled share).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: A coordinate this close (unit cube) to 0 or 1 counts as on the bound.
BOUND_TOL = 1e-6
#: A controller this close (unit cube, Euclidean) to an earlier one of the same robot is a near-duplicate.
DUPLICATE_RADIUS = 0.05

DEFINITIONS = {
    "normalised_regret": "(f* - best noise-free f among the first `budget` experiments) / (f* - median f of "
    "20000 uniform points); 0 = optimum found, 1 = a typical random point",
    "budgets": "after wafer w: w * wafer_size * trials experiments, equal for every method",
    "bound_share": f"share of proposed controller coordinates (unit cube) within {BOUND_TOL} of 0 or 1",
    "morph_bound_share": f"share of the robots' morphology coordinates within {BOUND_TOL} of 0 or 1",
    "duplicate_share": f"share of proposals within {DUPLICATE_RADIUS} (Euclidean, unit-cube controller space) "
    "of an earlier proposal for the same robot",
    "aggregation": "regret: median (and quartiles) over seeds; shares: mean over seeds",
}


def bound_flags(U: np.ndarray, tol: float = BOUND_TOL) -> np.ndarray:
    """``(n, d)`` booleans: coordinate on a bound of the unit cube."""
    U = np.asarray(U, dtype=float)
    return (U <= tol) | (U >= 1.0 - tol)


def duplicate_flags(U: np.ndarray, robots: Sequence[int], radius: float = DUPLICATE_RADIUS) -> np.ndarray:
    """``(n,)`` booleans: row ``j`` lies within ``radius`` of an earlier row ``i < j`` of the same robot."""
    U = np.asarray(U, dtype=float)
    owner = np.asarray(robots)
    out = np.zeros(U.shape[0], dtype=bool)
    for j in range(1, U.shape[0]):
        earlier = U[:j][owner[:j] == owner[j]]
        if earlier.size:
            out[j] = bool(np.min(np.linalg.norm(earlier - U[j], axis=1)) <= radius)
    return out


def run_metrics(
    rows: list[dict[str, Any]], f_star: float, f_med: float, budgets: Sequence[int]
) -> dict[str, Any]:
    """Regret, best value and shares of one run at each budget."""
    f = np.array([r["f"] for r in rows])
    U = np.array([r["u_c"] for r in rows])
    robots = [r["robot"] for r in rows]
    on_bound = bound_flags(U)
    dup = duplicate_flags(U, robots)
    out: dict[str, list[float]] = {k: [] for k in ("best_f", "regret", "bound_share", "duplicate_share")}
    out["morph_bound_share"] = []
    for b in budgets:
        b = min(int(b), len(rows))
        best = float(np.max(f[:b]))
        out["best_f"].append(best)
        out["regret"].append((f_star - best) / (f_star - f_med))
        out["bound_share"].append(float(on_bound[:b].mean()))
        out["duplicate_share"].append(float(dup[:b].mean()))
        first: dict[int, list[float]] = {}
        for r in rows[:b]:
            first.setdefault(r["robot"], r["u_m"])
        out["morph_bound_share"].append(float(bound_flags(np.array(list(first.values()))).mean()))
    return out


def summarise(
    results: dict[tuple[str, str, int], list[dict[str, Any]]],
    campaign: Any,
    *,
    families: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
) -> dict[str, Any]:
    """The summary of a suite run: definitions, per-run metrics, per (family, method) aggregates."""
    from fabloop.bench.suite_functions import make_function

    per_wafer = campaign.wafer_size * campaign.trials
    budgets = [w * per_wafer for w in range(1, campaign.n_wafers + 1)]
    runs = []
    fams: dict[str, Any] = {}
    for fam in families:
        fn0 = make_function(fam, int(seeds[0]))
        entry: dict[str, Any] = {
            "d_m": fn0.d_m,
            "d_c": fn0.d_c,
            "f_star": fn0.f_star,
            "optimum_on_bound": fn0.optimum_on_bound,
            "noise_sd": fn0.noise_sd,
            "methods": {},
        }
        med = {int(s): make_function(fam, int(s)).median_value() for s in seeds}
        for method in methods:
            per_seed = []
            for s in seeds:
                rows = results[(fam, method, int(s))]
                m = run_metrics(rows, fn0.f_star, med[int(s)], budgets)
                runs.append({"family": fam, "method": method, "seed": int(s), "f_median": med[int(s)], **m})
                per_seed.append(m)
            reg = np.array([m["regret"] for m in per_seed])
            entry["methods"][method] = {
                "n_seeds": len(per_seed),
                "regret_median": np.median(reg, axis=0).tolist(),
                "regret_q25": np.quantile(reg, 0.25, axis=0).tolist(),
                "regret_q75": np.quantile(reg, 0.75, axis=0).tolist(),
                **{
                    k: np.mean([m[k] for m in per_seed], axis=0).tolist()
                    for k in ("bound_share", "duplicate_share", "morph_bound_share")
                },
            }
        fams[fam] = entry
    summary = {
        "definitions": DEFINITIONS,
        "campaign": {**vars(campaign), "n_experiments": budgets[-1]},
        "budgets": budgets,
        "families": fams,
        "runs": runs,
    }
    summary["acceptance"] = acceptance(summary)
    return summary


#: The method the acceptance checks are about, and its peers.
SUBJECT = "hpc-bbo-contextual"
TPE_PEERS = ("tpe-robot", "tpe-joint")
#: Largest share of controller coordinates on a bound allowed where the optimum is inside the box.
MAX_BOUND_SHARE = 0.10


def acceptance(summary: dict[str, Any]) -> dict[str, Any]:
    """Issue 16's acceptance checks per family, from a summary (a check is ``None`` when a method is missing).

    ``vs_random``: the subject's median regret is at most random search's at every budget;
    ``vs_tpe``: at most each TPE peer's from the second wafer on; ``bound_share``: where the optimum is
    inside the box, at most :data:`MAX_BOUND_SHARE` of its controller coordinates on a bound (at every
    budget, cumulative).
    """
    out: dict[str, Any] = {}
    for fam, entry in summary["families"].items():
        ms = entry["methods"]
        if SUBJECT not in ms:
            continue
        me = np.array(ms[SUBJECT]["regret_median"])
        checks: dict[str, Any] = {"vs_random": None, "vs_tpe": None, "bound_share": None}
        if "random" in ms:
            checks["vs_random"] = bool(np.all(me <= np.array(ms["random"]["regret_median"])))
        peers = [np.array(ms[t]["regret_median"]) for t in TPE_PEERS if t in ms]
        if peers:
            checks["vs_tpe"] = bool(all(np.all(me[1:] <= p[1:]) for p in peers))
        if not entry["optimum_on_bound"]:
            checks["bound_share"] = bool(max(ms[SUBJECT]["bound_share"]) <= MAX_BOUND_SHARE)
        out[fam] = checks
    return out


def acceptance_table(summary: dict[str, Any]) -> str:
    """The acceptance checks as a markdown table (``-`` where a check does not apply)."""
    lines = [
        f"| family | {SUBJECT} <= random (every wafer) | <= each TPE peer (wafer 2 on) | "
        f"<= {100 * MAX_BOUND_SHARE:.0f} % coords on a bound (optimum inside) |",
        "|---|---|---|---|",
    ]
    mark = {True: "pass", False: "FAIL", None: "-"}
    for fam, c in acceptance(summary).items():
        lines.append(f"| {fam} | {mark[c['vs_random']]} | {mark[c['vs_tpe']]} | {mark[c['bound_share']]} |")
    return "\n".join(lines) + "\n"


def _pct(values: Sequence[float]) -> str:
    return " / ".join(f"{100 * v:.0f}" for v in values)


def markdown_table(summary: dict[str, Any]) -> str:
    """Per family: median regret after each wafer, and the shares (%) after each wafer."""
    n_w = len(summary["budgets"])
    head = " | ".join(f"w{w}" for w in range(1, n_w + 1))
    lines = []
    for fam, entry in summary["families"].items():
        where = "on a bound" if entry["optimum_on_bound"] else "inside"
        noise = f", noise sd {entry['noise_sd']}" if entry["noise_sd"] else ""
        lines += [
            f"### {fam} ({entry['d_m']} + {entry['d_c']}, optimum {where}{noise})",
            "",
            f"| method | median regret {head} | ctrl on bound % | near-dup % | morph on bound % |",
            "|---|" + "---|" * n_w + "---|---|---|",
        ]
        for method, m in entry["methods"].items():
            regs = " | ".join(f"{v:.3f}" for v in m["regret_median"])
            lines.append(
                f"| {method} | {regs} | {_pct(m['bound_share'])} | {_pct(m['duplicate_share'])} | "
                f"{_pct(m['morph_bound_share'])} |"
            )
        lines.append("")
    lines.append(
        "Regret: median over seeds after each wafer; shares: mean over seeds, cumulative after each "
        "wafer (w1 / w2 / ...)."
    )
    if any(c is not None for checks in acceptance(summary).values() for c in checks.values()):
        lines += ["", "### acceptance checks (issue 16)", "", acceptance_table(summary)]
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], out_dir: Path) -> list[Path]:
    """``regret.png`` (median regret vs wafer, quartile band, per family) and ``shares.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = list(summary["families"])
    n_w = len(summary["budgets"])
    cols = min(4, len(fams))
    rows = -(-len(fams) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False)
    x = np.arange(1, n_w + 1)
    for ax, fam in zip(axes.flat, fams):
        for method, m in summary["families"][fam]["methods"].items():
            (line,) = ax.plot(x, m["regret_median"], marker="o", label=method)
            ax.fill_between(x, m["regret_q25"], m["regret_q75"], color=line.get_color(), alpha=0.15)
        e = summary["families"][fam]
        ax.set_title(f"{fam} ({e['d_m']}+{e['d_c']})")
        ax.set_xticks(x)
        ax.set_xlabel("wafer")
        ax.set_ylabel("normalised regret")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(fams) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("median normalised regret over seeds (band: quartiles)")
    fig.tight_layout()
    p1 = out_dir / "regret.png"
    fig.savefig(p1, dpi=110)
    plt.close(fig)

    methods = list(summary["families"][fams[0]]["methods"])
    fig, axes = plt.subplots(1, 2, figsize=(max(9.0, 1.8 * len(fams)), 3.8))
    width = 0.8 / len(methods)
    for ax, key, label in (
        (axes[0], "bound_share", "controller coords on a bound"),
        (axes[1], "duplicate_share", "near-duplicate proposals"),
    ):
        for i, method in enumerate(methods):
            vals = [summary["families"][f]["methods"][method][key][-1] for f in fams]
            ax.bar(np.arange(len(fams)) + i * width, vals, width, label=method)
        ax.set_xticks(np.arange(len(fams)) + 0.4 - width / 2)
        ax.set_xticklabels(fams, rotation=30, fontsize=8)
        ax.set_title(f"{label}, share at the full budget", fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    p2 = out_dir / "shares.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [p1, p2]


def write_outputs(out_dir: Path, summary: dict[str, Any], results: dict[tuple[str, str, int], list]) -> None:
    """Rows, ``manifest.json``, ``summary.json``, ``table.md`` and the two figures under ``out_dir``."""
    from fabloop.bench.suite_run import write_rows

    out_dir.mkdir(parents=True, exist_ok=True)
    for (fam, method, seed), rows in sorted(results.items()):
        write_rows(out_dir / "rows" / f"{fam}__{method}__seed{seed}.jsonl", rows)
    (out_dir / "manifest.json").write_text(json.dumps(summary["manifest"], indent=2) + "\n")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out_dir / "table.md").write_text(markdown_table(summary))
    plot(summary, out_dir)
