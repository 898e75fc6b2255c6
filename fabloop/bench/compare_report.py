"""``fabloop bench report``: Fig. 3, the cycle tables, cycles-to-target, Table I and Fig. 4 of a run.

Reads a run directory of ``fabloop bench compare`` (finished runs only), writes to the report directory

* ``fig3_learning_curves.png``: best-so-far (median, 35-65th percentile band) against fabrication
  cycles, morphologies and experiments;
* ``fig4_morphology_gp.png``: three 2-D slices of the morphology GP mean fitted on the contextual runs'
  ``(theta_m, R*)``, each fixing one leg scale at the best morphology's;
* ``summary.json``: every number of the report (compact; the raw rows stay in the run directory,
  with a gzipped copy ``rows.jsonl.gz`` when it is small);
* ``README.md``: the tables, the figures and the commands that made them (plus the hand-written
  ``NOTES.md`` of the report directory, when there is one).
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from fabloop.bench.compare_analysis import (
    REFERENCE_METHOD,
    TABLE_CYCLES,
    TARGET_METHOD,
    best_pairs,
    cross_table,
    group_runs,
    jsonable,
    summarise,
)
from fabloop.bench.compare_presets import HPC_METHODS, METHODS, Preset
from fabloop.bench.compare_run import MANIFEST, ROWS_DIR, read_rows, sim_config_for

#: Gzipped rows are copied next to the report only below this size (bytes).
MAX_ROWS_GZ_BYTES = 2_000_000
#: The paper's headline numbers (Fig. 3 caption).
PAPER = {
    "cycles_hpc": 4,
    "cycles_standard_bo": 21,
    "improvement_noncontextual": 267,
    "improvement_contextual": 360,
}

_LABELS = {
    "hpc-bbo-contextual": "HPC-BBO contextual",
    "hpc-bbo": "HPC-BBO non-contextual",
    "hpc-bbo-contextual-parallel": "HPC-BBO contextual, parallel robots",
    "standard-bo": "standard BO",
    "cma-es": "CMA-ES",
    "random": "random search",
}
_COLORS = {
    "hpc-bbo-contextual": "tab:red",
    "hpc-bbo": "tab:orange",
    "hpc-bbo-contextual-parallel": "tab:purple",
    "standard-bo": "tab:blue",
    "cma-es": "tab:green",
    "random": "tab:gray",
}


def load_run(
    run_dir: Path, *, include_partial: bool = True
) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, int]]:
    """The manifest, the rows, and the unfinished runs included (stem -> complete cycles kept).

    An unfinished run contributes its *complete* fabrication cycles (HPC-BBO: the wafers whose robots
    were all tuned; a baseline: every evaluation): best-so-far up to cycle ``c`` only depends on cycles
    ``1..c``, so these prefixes are exact. The report counts the runs behind every cycle.

    Raises:
        FileNotFoundError: no manifest or no rows.
    """
    mpath = run_dir / MANIFEST
    if not mpath.exists():
        raise FileNotFoundError(
            f"{run_dir} has no {MANIFEST}; run `fabloop bench compare --out {run_dir}` first"
        )
    manifest = json.loads(mpath.read_text())
    preset = Preset.from_dict(manifest["preset"])
    rows: list[dict[str, Any]] = []
    for f in sorted((run_dir / ROWS_DIR).glob("*.jsonl")):
        rows.extend(read_rows(f))
    partial: dict[str, int] = {}
    for f in sorted((run_dir / ROWS_DIR).glob("*.jsonl.part")):
        stem = f.name.removesuffix(".jsonl.part")
        if not include_partial:
            partial[stem] = 0
            continue
        prefix = complete_cycles(read_rows(f), preset)
        partial[stem] = max((r["cycle"] for r in prefix), default=0)
        rows.extend(prefix)
    if not rows:
        raise FileNotFoundError(f"{run_dir} has no evaluations yet")
    return manifest, rows, partial


def complete_cycles(rows: list[dict[str, Any]], preset: Preset) -> list[dict[str, Any]]:
    """The rows of an unfinished run's complete cycles (HPC-BBO: drop the wafer still being tuned)."""
    if not rows or rows[0]["method"] not in HPC_METHODS:
        return rows
    last = max(r["cycle"] for r in rows)
    robots_last = {r["morphology_index"] for r in rows if r["cycle"] == last}
    done = [
        k
        for k in robots_last
        if sum(r["scored"] for r in rows if r["morphology_index"] == k) >= preset.n_ctrl_iters
    ]
    if len(done) == preset.wafer_size:
        return rows
    return [r for r in rows if r["cycle"] < last]


def write_report(
    run_dir: Path, out_dir: Path, *, cross_eval: bool = True, include_partial: bool = True, command: str = ""
) -> dict[str, Any]:
    """Analyse a comparison run and write the figures, ``summary.json`` and ``README.md``.

    Args:
        run_dir: Run directory of ``fabloop bench compare``.
        out_dir: Report directory (created).
        cross_eval: Simulate Table I's 16 (morphology, controller) combinations.
        include_partial: Use the complete cycles of unfinished runs (see :func:`load_run`).
        command: The report command line, quoted in the README.

    Returns:
        The summary written (plus ``"headline"``: short lines for the console).
    """
    import matplotlib

    matplotlib.use("Agg")
    manifest, rows, partial = load_run(run_dir, include_partial=include_partial)
    preset = Preset.from_dict(manifest["preset"])
    groups = group_runs(rows)
    for m, runs in groups.items():
        expected = preset.n_wafers if m in HPC_METHODS else preset.baseline_evals
        for c in runs:
            c.complete = len(c.by_cycle) == expected
    summary = summarise(groups, METHODS)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_learning_curves(summary, out_dir / "fig3_learning_curves.png")
    table1 = cross_evaluate(groups, preset) if cross_eval else None
    fig4 = plot_morphology_gp(groups, out_dir / "fig4_morphology_gp.png")
    summary["table1"] = table1
    summary["fig4"] = fig4
    summary["preset"] = preset.to_dict()
    summary["manifest"] = {
        k: manifest.get(k)
        for k in ("command", "commands", "git_revision", "source_sha256", "sim_config_hash", "created_utc")
    }
    summary["partial_runs"] = partial
    summary["report_command"] = command
    rows_gz = out_dir / "rows.jsonl.gz"
    payload = gzip.compress("".join(json.dumps(r) + "\n" for r in rows).encode(), mtime=0)
    if len(payload) <= MAX_ROWS_GZ_BYTES:
        rows_gz.write_bytes(payload)
        summary["rows_file"] = rows_gz.name
    else:
        if rows_gz.exists():
            rows_gz.unlink()
        summary["rows_file"] = None
    summary["_groups"] = groups
    summary["headline"] = headline(summary)
    notes_path = out_dir / "NOTES.md"
    summary["notes"] = notes_path.read_text() if notes_path.exists() else None
    compact = jsonable(
        {k: v for k, v in summary.items() if k not in ("bands", "_groups")}
        | {"bands": _compact_bands(summary["bands"])}
    )
    (out_dir / "summary.json").write_text(json.dumps(compact, indent=1))
    (out_dir / "README.md").write_text(render_markdown(summary, manifest, run_dir))
    summary.pop("_groups")
    return summary


def _compact_bands(bands: dict[str, Any]) -> dict[str, Any]:
    """Bands rounded to 4 decimals (the figures' data, small enough to commit)."""
    return {
        m: {axis: {k: np.round(v, 4).tolist() for k, v in b.items()} for axis, b in axes.items()}
        for m, axes in bands.items()
    }


# -- Fig. 3 --------------------------------------------------------------------------------------------------
def plot_learning_curves(summary: dict[str, Any], path: Path) -> None:
    """Fig. 3: median and 35-65th percentile of best-so-far against cycles, morphologies, experiments."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 5.0), sharey=True)
    titles = {
        "cycle": "fabrication cycles",
        "morphology": "morphologies evaluated",
        "experiment": "experiments",
    }
    for ax, axis in zip(axes, ("cycle", "morphology", "experiment")):
        for m in summary["methods"]:
            b = summary["bands"][m][axis]
            x = np.arange(1, len(b["median"]) + 1)
            style = "--" if m == "hpc-bbo-contextual-parallel" else "-"
            n = summary["n_runs"][m]
            counts = np.asarray(b["n"])
            full = counts == counts.max()
            # solid while every run contributes; dotted where only longer (finished) runs remain
            med = np.asarray(b["median"], dtype=float)
            ax.plot(
                x, np.where(full, med, np.nan), style, color=_COLORS[m], lw=1.8, label=f"{_LABELS[m]} (n={n})"
            )
            if not full.all():
                tail = np.where(~full | np.roll(~full, -1), med, np.nan)
                ax.plot(x, tail, ":", color=_COLORS[m], lw=1.2)
            ax.fill_between(x, b["p35"], b["p65"], where=counts >= 2, color=_COLORS[m], alpha=0.15, lw=0)
        ax.set_xscale("log")
        ax.set_xlabel(f"{titles[axis]} (log scale)")
        ax.grid(True, which="both", alpha=0.3)
    if "cycles_to_target" in summary:
        tau = summary["cycles_to_target"]["target"]
        axes[0].axhline(tau, color="k", lw=0.8, ls=":", label=f"target τ = {tau:.2f} m")
    axes[0].set_ylabel("best reward so far (m)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Best-so-far reward: median and 35th-65th percentile over seeds", fontsize=11)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=80)
    plt.close(fig)


# -- Table I -------------------------------------------------------------------------------------------------
def cross_evaluate(groups: dict[str, Any], preset: Preset, n: int = 4) -> dict[str, Any]:
    """Table I: each of the ``n`` best robots' controllers on each of their morphologies (n² episodes).

    Returns:
        ``{"pairs", "rewards" (n, n) [controller i, morphology j], "percent" (n, n), "diagonal_matches_log"}``.
    """
    from sim.rollout import SimEvaluator

    pairs = best_pairs(groups, n)
    sim = SimEvaluator(sim_config_for(preset))
    try:
        R = np.array([[sim.evaluate(pj["theta_m"], pi["theta_c"]).reward for pj in pairs] for pi in pairs])
    finally:
        sim.close()
    logged = np.array([p["reward"] for p in pairs])
    return {
        "pairs": pairs,
        "rewards": R.tolist(),
        "percent": cross_table(R).tolist(),
        "diagonal_matches_log": bool(np.allclose(np.diag(R), logged, rtol=1e-9, atol=1e-9)),
        "n_pairs": len(pairs),
    }


# -- Fig. 4 --------------------------------------------------------------------------------------------------
def plot_morphology_gp(groups: dict[str, Any], path: Path, grid: int = 41) -> dict[str, Any] | None:
    """Fig. 4: the morphology GP on the contextual runs' ``(theta_m, R*)``, three 2-D mean slices.

    The GP (optimizer's Matern-5/2 ARD, MAP fit) is fitted on the robots of every contextual HPC-BBO
    seed pooled; each slice fixes one leg scale at the best robot's value.

    Returns:
        ``{"n_points", "best_morphology", "best_reward", "slices": [{"fixed", "max_mean", "argmax"}]}``,
        or None without contextual runs.
    """
    import matplotlib.pyplot as plt

    from optimizer import PAPER_MORPHOLOGY_SPACE, GaussianProcess

    runs = groups.get(TARGET_METHOD) or groups.get("hpc-bbo-contextual-parallel")
    if not runs:
        return None
    robots = [rb for c in runs for rb in c.robots if math.isfinite(rb.score)]
    X = np.array([rb.theta_m for rb in robots])
    y = np.array([rb.score for rb in robots])
    space = PAPER_MORPHOLOGY_SPACE
    gp = GaussianProcess().fit(space.to_unit(X), y, rng=np.random.default_rng(0))
    best = X[int(np.argmax(y))]
    names = ["front", "middle", "rear"]
    lo, hi = space.bounds[:, 0], space.bounds[:, 1]
    g = np.linspace(0.0, 1.0, grid)
    slices = []
    means = []
    for fixed in range(3):
        free = [j for j in range(3) if j != fixed]
        A, B = np.meshgrid(g, g)
        U = np.empty((grid * grid, 3))
        U[:, fixed] = space.to_unit(best)[fixed]
        U[:, free[0]] = A.ravel()
        U[:, free[1]] = B.ravel()
        means.append(gp.predict_mean(U).reshape(grid, grid))
        k = int(np.argmax(means[-1]))
        slices.append(
            {
                "fixed": names[fixed],
                "fixed_value": float(best[fixed]),
                "max_mean": float(means[-1].ravel()[k]),
                "argmax": {
                    names[free[0]]: float(lo[free[0]] + A.ravel()[k] * (hi[free[0]] - lo[free[0]])),
                    names[free[1]]: float(lo[free[1]] + B.ravel()[k] * (hi[free[1]] - lo[free[1]])),
                },
            }
        )
    vmin = min(float(m.min()) for m in means)
    vmax = max(float(m.max()) for m in means)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for fixed, (ax, mean) in enumerate(zip(axes, means)):
        free = [j for j in range(3) if j != fixed]
        im = ax.imshow(
            mean,
            origin="lower",
            extent=(lo[free[0]], hi[free[0]], lo[free[1]], hi[free[1]]),
            vmin=vmin,
            vmax=vmax,
            cmap="viridis",
            aspect="auto",
        )
        near = np.abs(X[:, fixed] - best[fixed]) <= 0.1 * (hi[fixed] - lo[fixed])
        ax.scatter(
            X[near, free[0]],
            X[near, free[1]],
            s=8,
            c="w",
            edgecolors="k",
            linewidths=0.3,
            label="robots within ±10 % of the fixed scale",
        )
        ax.plot(best[free[0]], best[free[1]], "r*", ms=12, label="best robot")
        ax.set_xlabel(f"{names[free[0]]} leg scale")
        ax.set_ylabel(f"{names[free[1]]} leg scale")
        ax.set_title(f"{names[fixed]} leg scale fixed at {best[fixed]:.2f}", fontsize=10)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.colorbar(im, ax=axes, shrink=0.85, label="GP mean of R* (m)")
    fig.suptitle(
        f"Morphology GP of contextual HPC-BBO ({len(y)} robots, {len(runs)} seeds pooled)", fontsize=11
    )
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return {
        "n_points": len(y),
        "n_runs": len(runs),
        "best_morphology": best.tolist(),
        "best_reward": float(y.max()),
        "lengthscales": list(gp.hyperparameters.lengthscales) if gp.hyperparameters is not None else None,
        "slices": slices,
    }


# -- text ------------------------------------------------------------------------------------------------------
def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return f"{v:.{digits}f}"


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.0f} %"


def headline(summary: dict[str, Any]) -> dict[str, Any]:
    """The numbers the closing note quotes: cycles-to-target ratios and improvements, next to the paper's."""
    lines = []
    out: dict[str, Any] = {"paper": PAPER}
    ctt = summary.get("cycles_to_target")
    if ctt:
        tau = ctt["target"]
        lines.append(f"target τ = {tau:.3f} m (contextual HPC-BBO median at cycle {ctt['target_cycle']})")
        for m, e in ctt["methods"].items():
            ratio = e.get("ratio_vs_standard_bo") or {}
            c = e["median_curve"]
            c_text = f"> {e['budget_cycles']}" if math.isinf(c) else f"{c:.0f}"
            text = f"{m}: median curve reaches τ at cycle {c_text} (seeds reaching: {e['n_reached']}/{len(e['per_seed'])})"
            if m.startswith("hpc"):
                text += f"; standard BO / {m} = {ratio.get('text', 'n/a')} (paper: 21 / 4 = 5.25)"
            lines.append(text)
        out["cycles_to_target"] = {
            m: {
                "cycles": e["median_curve"],
                "ratio_vs_standard_bo": (e.get("ratio_vs_standard_bo") or {}).get("text"),
            }
            for m, e in ctt["methods"].items()
        }
        out["target"] = tau
    low = summary.get("cycles_to_target_first_wafer")
    if low:
        parts = []
        for m in ("hpc-bbo-contextual", "hpc-bbo", "standard-bo", "cma-es", "random"):
            if m in low["methods"]:
                c = low["methods"][m]["median_curve"]
                parts.append(
                    f"{m} {'> ' + str(low['methods'][m]['budget_cycles']) if math.isinf(c) else f'{c:.0f}'}"
                )
        lines.append(
            f"lower target {low['target']:.3f} m (contextual cycle-1 median), cycles: " + ", ".join(parts)
        )
        out["cycles_to_lower_target"] = {m: e["median_curve"] for m, e in low["methods"].items()}
    imp = summary.get("improvement_vs_standard_bo")
    if imp:
        out["improvement_vs_standard_bo"] = imp["methods"]
        for m in ("hpc-bbo", "hpc-bbo-contextual", "hpc-bbo-contextual-parallel"):
            if m in imp["methods"]:
                vals = ", ".join(f"c{c}: {_pct(v)}" for c, v in imp["methods"][m].items())
                paper = {"hpc-bbo": "+267 %", "hpc-bbo-contextual": "+360 %"}.get(m, "—")
                lines.append(f"{m} vs standard BO at matched cycles: {vals}  (paper: {paper})")
                lines.append(
                    f"{m} final vs standard BO final (cycle {imp['reference_final_cycle']}): "
                    f"{_pct(imp['vs_final'][m])}"
                )
    out["lines"] = lines
    return out


def render_markdown(summary: dict[str, Any], manifest: dict[str, Any], run_dir: Path) -> str:
    """The report, in markdown."""
    p = summary["preset"]
    methods = summary["methods"]
    L: list[str] = []
    L.append(f"# HPC-BBO against standard BO, CMA-ES and random search: `{p['name']}` preset\n")
    L.append(
        "Reproduction of Fig. 3, Table I and Fig. 4 of Liao et al., *Data-efficient Learning of Morphology and "
        "Controller for a Microrobot* (ICRA 2019) on fabloop's PyBullet hexapod, with the optimizer engine the "
        "service and the workers use (docs/algorithm.md §6).\n"
    )
    L.append("## How this was made\n")
    L.append("```")
    for c in manifest.get("commands") or [manifest.get("command")]:
        L.append(c)
    L.append(summary.get("report_command") or f"fabloop bench report --run {run_dir}")
    L.append("```\n")
    L.append(
        f"Budget: HPC-BBO {p['n_wafers']} wafers × {p['wafer_size']} robots × {p['n_ctrl_iters']} model-based "
        f"controller trials per robot (the controller search of docs/robust-search.md) ({p['n_ctrl_init']} random initial controllers: contextual once per campaign, "
        f"non-contextual per robot); baselines {p['baseline_evals']} evaluations over the joint 11-d box "
        f"(standard BO starts with {p['standard_bo_init']} random points); episodes of {p['n_control_steps']} control "
        f"steps ({p['n_control_steps'] * 0.05:.2f} s); parallel contextual shares sibling trials every "
        f"{p['share_every']} rounds. Seeds per method: "
        + ", ".join(f"{m} {summary['n_runs'][m]}" for m in methods)
        + f". Simulator config hash `{manifest.get('sim_config_hash')}`, git `{(manifest.get('git_revision') or '?')[:10]}`, "
        f"source sha256 {manifest.get('source_sha256')}.\n"
    )
    if summary.get("partial_runs"):
        L.append(
            "**Unfinished runs** (stopped at the session's deadline), included with their complete cycles only: "
            + ", ".join(f"{k} ({v} cycles)" for k, v in summary["partial_runs"].items())
            + ". The tables give the number of runs behind each value.\n"
        )
    L.append(
        "Accounting (docs/algorithm.md §6): one HPC-BBO fabrication cycle is one wafer of "
        f"{p['wafer_size']} morphologies; one baseline evaluation is one cycle, one morphology and one experiment. "
        "A robot's score R* is the best of its model-based trials (random initial controllers excluded, docs/algorithm.md §4); a "
        f"baseline evaluation is a robot with one trial. Rewards are metres walked along +x in "
        f"{p['n_control_steps'] * 0.05:.2f} s minus 0.1·|Δy| (`reward_mode=forward`).\n"
    )
    L.append("## Fig. 3: learning curves\n")
    L.append("![Fig. 3](fig3_learning_curves.png)\n")
    L.append(
        "Log-scaled x axes: HPC-BBO ends at its wafer budget, the baselines run on. A dotted line marks where an "
        "unfinished run has ended and the median is over fewer runs.\n"
    )
    L.append(
        "## Best-so-far at cycles "
        + ", ".join(map(str, TABLE_CYCLES))
        + " (median [35th–65th percentile], m)\n"
    )
    L.append("| method | " + " | ".join(f"cycle {c}" for c in TABLE_CYCLES) + " | final (cycle) |")
    L.append("|---|" + "---|" * (len(TABLE_CYCLES) + 1))
    for m in methods:
        cells = []
        for c in TABLE_CYCLES:
            e = summary["table_cycles"][m][str(c)]
            cells.append(
                "—"
                if e["median"] is None or math.isnan(e["median"])
                else f"{e['median']:.2f} [{e['p35']:.2f}–{e['p65']:.2f}]"
            )
        f = summary["final"][m]
        L.append(f"| {_LABELS[m]} | " + " | ".join(cells) + f" | {f['median_best']:.2f} ({f['cycles']}) |")
    L.append("")
    for key, title in (
        ("cycles_to_target", "Cycles to target"),
        (
            "cycles_to_target_first_wafer",
            "Cycles to a lower target: contextual HPC-BBO after its first wafer",
        ),
    ):
        ctt = summary.get(key)
        if not ctt:
            continue
        L.append(f"## {title}\n")
        L.append(
            f"Target τ = **{ctt['target']:.2f} m**, the contextual HPC-BBO median best-so-far at cycle "
            f'{ctt["target_cycle"]}. "Median curve" is the first cycle at which the method\'s median curve reaches τ '
            '(how the paper reads its 4 vs 21 months off Fig. 3); "per seed" lists each seed\'s first cycle ("never": '
            'not within the budget; "?": an unfinished run that has not reached it yet). The ratio '
            "is standard BO's cycles over the method's (paper: 21 / 4 = 5.25, \"a fifth of the time\").\n"
        )
        L.append("| method | median curve | per seed | seeds reaching τ | standard BO ÷ method |")
        L.append("|---|---|---|---|---|")
        for m in methods:
            e = ctt["methods"][m]
            mc = f"> {e['budget_cycles']}" if math.isinf(e["median_curve"]) else f"{e['median_curve']:.0f}"
            ps = ", ".join(
                "never" if math.isinf(v) else "?" if math.isnan(v) else f"{v:.0f}" for v in e["per_seed"]
            )
            ratio = (e.get("ratio_vs_standard_bo") or {}).get("text", "—") if m != REFERENCE_METHOD else "1"
            L.append(f"| {_LABELS[m]} | {mc} | {ps} | {e['n_reached']}/{len(e['per_seed'])} | {ratio} |")
        L.append("")
    imp = summary.get("improvement_vs_standard_bo")
    if imp:
        L.append("## Improvement over standard BO at matched cycles\n")
        L.append(
            "100·(median_method / median_standard-BO − 1) of best-so-far at the same number of fabrication cycles "
            '(the paper: +267 % non-contextual, +360 % contextual; "n/a" where standard BO\'s median is ≤ 0). '
            "Below, the same at a matched number of morphologies (robots built), where the batch is no advantage.\n"
        )
        cyc = imp["cycles"]
        ref_end = imp["reference_final_cycle"]
        L.append(
            "| method | "
            + " | ".join(f"cycle {c}" for c in cyc)
            + f" | own final vs standard BO at cycle {ref_end} (finished runs) |"
        )
        L.append("|---|" + "---|" * (len(cyc) + 1))
        for m, vals in imp["methods"].items():
            L.append(
                f"| {_LABELS[m]} | "
                + " | ".join(_pct(vals[str(c)]) for c in cyc)
                + f" | {_pct(imp['vs_final'][m])} |"
            )
        L.append("")
        morph_keys = sorted({int(k) for vals in imp["morphologies"].values() for k in vals})
        L.append("| method | " + " | ".join(f"{n} robots" for n in morph_keys) + " |")
        L.append("|---|" + "---|" * len(morph_keys))
        for m, vals in imp["morphologies"].items():
            L.append(f"| {_LABELS[m]} | " + " | ".join(_pct(vals.get(str(n))) for n in morph_keys) + " |")
        L.append("")
    t1 = summary.get("table1")
    if t1:
        L.append("## Table I: cross-evaluation of the 4 best robots\n")
        L.append(
            "The 4 best robots over all runs and methods (greedily by R*, skipping near-copies: picked morphologies differ "
            "by ≥ 10 % of the range in some leg scale), each with the controller of its best trial. Entry (i, j) is "
            "100·(R(m_j, c_i) − R(m_j, c_j)) / R(m_j, c_j): controller i on morphology j, relative to morphology j's "
            f"own controller (16 episodes re-simulated; diagonal reproduces the logged rewards: "
            f"{'yes' if t1['diagonal_matches_log'] else 'NO'}).\n"
        )
        n = t1["n_pairs"]
        L.append("| | " + " | ".join(f"morphology {j + 1}" for j in range(n)) + " |")
        L.append("|---|" + "---|" * n)
        for i in range(n):
            cells = ["—" if i == j else _pct(t1["percent"][i][j]) for j in range(n)]
            L.append(f"| controller {i + 1} | " + " | ".join(cells) + " |")
        L.append("")
        L.append("| robot | from | leg scales (front, mid, rear) | R* (m) |")
        L.append("|---|---|---|---|")
        for j, pr in enumerate(t1["pairs"]):
            L.append(
                f"| {j + 1} | {pr['method']} seed {pr['seed']}, cycle {pr['cycle']} | "
                + ", ".join(f"{v:.2f}" for v in pr["theta_m"])
                + f" | {pr['reward']:.2f} |"
            )
        L.append("")
    f4 = summary.get("fig4")
    if f4:
        L.append("## Fig. 4: the morphology GP\n")
        L.append("![Fig. 4](fig4_morphology_gp.png)\n")
        bm = ", ".join(f"{v:.2f}" for v in f4["best_morphology"])
        L.append(
            f"GP (Matern-5/2 ARD, MAP) on the {f4['n_points']} contextual HPC-BBO robots of {f4['n_runs']} seeds (pooled), "
            f"slices through the best robot (leg scales {bm}, R* = {f4['best_reward']:.2f} m). Slice maxima: "
            + "; ".join(
                f"{s['fixed']} fixed → max {s['max_mean']:.2f} at "
                + ", ".join(f"{k} {v:.2f}" for k, v in s["argmax"].items())
                for s in f4["slices"]
            )
            + ".\n"
        )
    if "hpc-bbo-contextual-parallel" in methods and TARGET_METHOD in methods:
        L.append("## Parallel vs sequential contextual tuning\n")
        seq_runs = {c.seed: c for c in summary["_groups"][TARGET_METHOD]}
        par_runs = {c.seed: c for c in summary["_groups"]["hpc-bbo-contextual-parallel"]}
        common = sorted(set(seq_runs) & set(par_runs))
        pairs = []
        for sd in common:
            c = min(len(seq_runs[sd].by_cycle), len(par_runs[sd].by_cycle))
            pairs.append(
                f"seed {sd}, cycle {c}: {seq_runs[sd].by_cycle[c - 1]:.2f} / {par_runs[sd].by_cycle[c - 1]:.2f} m"
            )
        L.append(
            "Sequential (the paper's order: robot k of a wafer starts from robots 1..k−1) against parallel (the workers' "
            f"schedule: the wafer's robots tuned together, siblings' trials shared every {p['share_every']} rounds), "
            "best-so-far at the same seed and cycle (sequential / parallel): "
            + ("; ".join(pairs) if pairs else "no common seed yet")
            + ". The per-cycle medians are in the tables above.\n"
        )
    L.append("## Cost\n")
    L.append("| method | experiments per run | simulator s per run | optimizer s per run |")
    L.append("|---|---|---|---|")
    for m in methods:
        f = summary["final"][m]
        L.append(
            f"| {_LABELS[m]} | {f['experiments']} | {f['sim_s_per_run']:.0f} | {f['optimizer_s_per_run']:.0f} |"
        )
    L.append("")
    notes = summary.get("notes")
    if notes:
        L.append("## Notes\n")
        L.append(notes.strip() + "\n")
    L.append("## Headline, next to the paper\n")
    for line in summary["headline"]["lines"]:
        L.append(f"- {line}")
    L.append("")
    L.append(
        "Files: `summary.json` (every number above, and the curves' data), "
        + (
            "`rows.jsonl.gz` (every evaluation, one row each)"
            if summary.get("rows_file")
            else "raw rows left in the run directory (too large to commit)"
        )
        + ".\n"
    )
    return "\n".join(L)
