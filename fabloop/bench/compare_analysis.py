"""From evaluation rows to the paper's curves and tables (docs/algorithm.md §6). Pure numpy, no I/O.

Per run, the score of a robot (morphology) is ``R*``: the best of its scored trials (HPC-BBO: its
model-based trials, the random initial controllers excluded (docs/algorithm.md §4); a baseline evaluation is a robot with a
single trial). The three best-so-far curves of Fig. 3 are

* per fabrication cycle ``c``: the best ``R*`` of the robots of cycles ``1..c``;
* per morphology ``n``: the best ``R*`` of the first ``n`` robots, in fabrication order;
* per experiment ``e``: the best scored reward among the first ``e`` controller evaluations (NaN
  before the first scored one).

Across seeds a curve is summarised by its median and its 35th and 65th percentiles.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Cycles of the best-so-far table (docs/algorithm.md §6, Table 1).
TABLE_CYCLES: tuple[int, ...] = (1, 2, 4, 6)
#: The cycle whose contextual HPC-BBO median is the target of cycles-to-target.
TARGET_CYCLE = 4
TARGET_METHOD = "hpc-bbo-contextual"
REFERENCE_METHOD = "standard-bo"


@dataclass
class Robot:
    """One fabricated robot of one run.

    Attributes:
        cycle: Fabrication cycle, 1-based.
        index: Robot index in the run.
        theta_m: ``(3,)`` morphology.
        score: ``R*`` (best scored reward; -inf if none).
        theta_c_best: ``(8,)`` controller of that best trial.
        n_trials: Trials run on it.
    """

    cycle: int
    index: int
    theta_m: np.ndarray
    score: float
    theta_c_best: np.ndarray
    n_trials: int


@dataclass
class RunCurves:
    """The best-so-far curves and robots of one (method, seed) run.

    Attributes:
        method: Method name.
        seed: Seed.
        by_cycle: ``(n_cycles,)`` best-so-far after each cycle.
        by_morphology: ``(n_robots,)`` best-so-far after each robot.
        by_experiment: ``(n_experiments,)`` best-so-far after each evaluation.
        robots: The run's robots in fabrication order.
        wall_s: Simulator time summed over the run's evaluations, s.
        ask_s: Optimiser time summed over the run's evaluations, s.
        complete: False for the complete-cycle prefix of an unfinished run.
    """

    method: str
    seed: int
    by_cycle: np.ndarray
    by_morphology: np.ndarray
    by_experiment: np.ndarray
    robots: list[Robot] = field(default_factory=list)
    wall_s: float = 0.0
    ask_s: float = 0.0
    complete: bool = True


def run_curves(rows: Sequence[dict[str, Any]]) -> RunCurves:
    """Curves of one run from its rows (any order; sorted by ``experiment_index``).

    Raises:
        ValueError: on an empty run or rows of several runs.
    """
    if not rows:
        raise ValueError("a run needs at least one row")
    rows = sorted(rows, key=lambda r: r["experiment_index"])
    ids = {r["run_id"] for r in rows}
    if len(ids) != 1:
        raise ValueError(f"rows of several runs: {sorted(ids)}")
    by_robot: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_robot[r["morphology_index"]].append(r)
    robots = []
    for idx in sorted(by_robot):
        trials = by_robot[idx]
        scored = [t for t in trials if t["scored"]]
        best = max(scored, key=lambda t: t["reward"]) if scored else None
        robots.append(
            Robot(
                cycle=int(trials[0]["cycle"]),
                index=idx,
                theta_m=np.asarray(trials[0]["theta_m"], dtype=float),
                score=float(best["reward"]) if best else -math.inf,
                theta_c_best=np.asarray(best["theta_c"] if best else trials[0]["theta_c"], dtype=float),
                n_trials=len(trials),
            )
        )
    scores = np.array([rb.score for rb in robots])
    n_cycles = max(rb.cycle for rb in robots)
    per_cycle = np.full(n_cycles, -np.inf)
    for rb in robots:
        per_cycle[rb.cycle - 1] = max(per_cycle[rb.cycle - 1], rb.score)
    exp = np.array([r["reward"] if r["scored"] else -np.inf for r in rows])
    by_exp = np.maximum.accumulate(exp)
    by_exp[~np.isfinite(by_exp)] = np.nan
    return RunCurves(
        method=rows[0]["method"],
        seed=int(rows[0]["seed"]),
        by_cycle=_finite(np.maximum.accumulate(per_cycle)),
        by_morphology=_finite(np.maximum.accumulate(scores)),
        by_experiment=by_exp,
        robots=robots,
        wall_s=float(sum(r["wall_s"] for r in rows)),
        ask_s=float(sum(r.get("ask_s", 0.0) for r in rows)),
    )


def _finite(a: np.ndarray) -> np.ndarray:
    a = a.astype(float)
    a[~np.isfinite(a)] = np.nan
    return a


def group_runs(rows: Iterable[dict[str, Any]]) -> dict[str, list[RunCurves]]:
    """Curves of every run, grouped by method (runs sorted by seed)."""
    by_run: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_run[r["run_id"]].append(r)
    out: dict[str, list[RunCurves]] = defaultdict(list)
    for run_rows in by_run.values():
        c = run_curves(run_rows)
        out[c.method].append(c)
    return {m: sorted(v, key=lambda c: c.seed) for m, v in out.items()}


def band(curves: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """Median and 35th/65th percentiles across runs, position by position.

    Runs of different lengths are padded with NaN (a position counts the runs that reach it).

    Returns:
        ``{"median", "p35", "p65", "n"}``, each ``(max_len,)``.
    """
    if not curves:
        return {k: np.zeros(0) for k in ("median", "p35", "p65", "n")}
    length = max(len(c) for c in curves)
    M = np.full((len(curves), length), np.nan)
    for i, c in enumerate(curves):
        M[i, : len(c)] = c
    n = np.sum(np.isfinite(M), axis=0)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(M, axis=0)
            p35 = np.nanpercentile(M, 35, axis=0)
            p65 = np.nanpercentile(M, 65, axis=0)
    return {"median": med, "p35": p35, "p65": p65, "n": n}


def value_at(curve: np.ndarray, position: int) -> float:
    """``curve[position - 1]`` (1-based), NaN beyond its end."""
    return float(curve[position - 1]) if 1 <= position <= len(curve) else math.nan


def first_reaching(curve: np.ndarray, target: float) -> float:
    """1-based first position where ``curve >= target``; ``inf`` if never."""
    hits = np.flatnonzero(np.nan_to_num(curve, nan=-np.inf) >= target)
    return float(hits[0] + 1) if hits.size else math.inf


def improvement_pct(value: float, reference: float) -> float | None:
    """``100 (value / reference - 1)``; None when the reference is not positive (the ratio is meaningless)."""
    if not (math.isfinite(value) and math.isfinite(reference)) or reference <= 0:
        return None
    return 100.0 * (value / reference - 1.0)


def summarise(groups: dict[str, list[RunCurves]], methods: Sequence[str]) -> dict[str, Any]:
    """Every number of the report: bands, the cycle table, cycles-to-target, improvements.

    Args:
        groups: Output of :func:`group_runs`.
        methods: Methods in report order (those without runs are left out).

    Returns:
        A JSON-ready dict (NaN/inf become None / the string ``"inf"`` via :func:`jsonable`).
    """
    methods = [m for m in methods if m in groups]
    bands = {
        m: {
            axis: band([getattr(c, f"by_{axis}") for c in groups[m]])
            for axis in ("cycle", "morphology", "experiment")
        }
        for m in methods
    }
    table = {
        m: {
            str(c): {k: value_at(bands[m]["cycle"][k], c) for k in ("median", "p35", "p65")}
            | {"n_runs": int(value_at(bands[m]["cycle"]["n"], c)) if c <= len(bands[m]["cycle"]["n"]) else 0}
            for c in TABLE_CYCLES
        }
        for m in methods
    }
    out: dict[str, Any] = {
        "methods": methods,
        "n_runs": {m: len(groups[m]) for m in methods},
        "seeds": {m: [c.seed for c in groups[m]] for m in methods},
        "bands": bands,
        "table_cycles": table,
        "final": {
            m: {
                "cycles": len(bands[m]["cycle"]["median"]),
                "experiments": len(bands[m]["experiment"]["median"]),
                "median_best": float(bands[m]["cycle"]["median"][-1]),
                "per_seed_best": [float(c.by_cycle[-1]) for c in groups[m]],
                "sim_s_per_run": float(np.mean([c.wall_s for c in groups[m]])),
                "optimizer_s_per_run": float(np.mean([c.ask_s for c in groups[m]])),
            }
            for m in methods
        },
    }
    # Cycles-to-target: target = contextual HPC-BBO median at cycle 4 (or its last cycle, if shorter);
    # a second, lower target (its median after the first wafer) gives a finite ratio when the baselines
    # never reach the first.
    if TARGET_METHOD in bands:
        tb = bands[TARGET_METHOD]["cycle"]["median"]
        tcycle = min(TARGET_CYCLE, len(tb))
        out["cycles_to_target"] = _cycles_to_target(groups, bands, methods, float(tb[tcycle - 1]), tcycle)
        out["cycles_to_target_first_wafer"] = _cycles_to_target(groups, bands, methods, float(tb[0]), 1)
    # Improvement over standard BO at matched cycles (medians), docs/algorithm.md §6.
    if REFERENCE_METHOD in bands:
        ref = bands[REFERENCE_METHOD]["cycle"]["median"]
        hpc_last = max((len(bands[m]["cycle"]["median"]) for m in methods if m.startswith("hpc")), default=0)
        cycles = sorted(set(TABLE_CYCLES) | ({hpc_last} if hpc_last else set()))
        out["improvement_vs_standard_bo"] = {
            "cycles": cycles,
            "methods": {
                m: {
                    str(c): improvement_pct(value_at(bands[m]["cycle"]["median"], c), value_at(ref, c))
                    for c in cycles
                }
                for m in methods
                if m != REFERENCE_METHOD
            },
            # each method's final best against standard BO's final best (its whole budget)
            # (medians over the finished runs only: an unfinished run has no final value)
            "vs_final": {
                m: improvement_pct(_final_median(groups[m]), _final_median(groups[REFERENCE_METHOD]))
                for m in methods
                if m != REFERENCE_METHOD
            },
            "reference_final_cycle": len(ref),
            # the same at a matched number of morphologies (robots evaluated), where the batch is no advantage
            "morphologies": {
                m: {
                    str(n): improvement_pct(
                        value_at(bands[m]["morphology"]["median"], n),
                        value_at(bands[REFERENCE_METHOD]["morphology"]["median"], n),
                    )
                    for n in sorted({5, 10, 20, 30, len(bands[m]["morphology"]["median"])})
                }
                for m in methods
                if m != REFERENCE_METHOD
            },
        }
    return out


def _final_median(runs: Sequence[RunCurves]) -> float:
    """Median final best-so-far of the finished runs (NaN without any)."""
    finals = [float(c.by_cycle[-1]) for c in runs if c.complete]
    return float(np.median(finals)) if finals else math.nan


def _cycles_to_target(
    groups: dict[str, list[RunCurves]],
    bands: dict[str, Any],
    methods: Sequence[str],
    target: float,
    tcycle: int,
) -> dict[str, Any]:
    """Cycles each method needs to reach ``target``: from its median curve and per seed, and the ratio."""
    ctt: dict[str, Any] = {}
    for m in methods:
        curve = bands[m]["cycle"]["median"]
        # not reached in an unfinished run's prefix: unknown (NaN), not "never"
        per_seed = [
            v if (math.isfinite(v) or c.complete) else math.nan
            for c in groups[m]
            for v in [first_reaching(c.by_cycle, target)]
        ]
        ctt[m] = {
            "median_curve": first_reaching(curve, target),
            "per_seed": per_seed,
            "per_seed_median": float(np.median(per_seed)),
            "n_reached": int(sum(math.isfinite(v) for v in per_seed)),
            "n_unknown": int(sum(math.isnan(v) for v in per_seed)),
            "budget_cycles": len(curve),
        }
    ref = ctt.get(REFERENCE_METHOD)
    for m in methods:
        entry = ctt[m]
        entry["ratio_vs_standard_bo"] = (
            _ratio(ref["median_curve"], entry["median_curve"], ref["budget_cycles"]) if ref else None
        )
    return {"target": target, "target_cycle": tcycle, "target_method": TARGET_METHOD, "methods": ctt}


def _ratio(ref_cycles: float, cycles: float, ref_budget: int) -> dict[str, Any]:
    """Cycles-to-target ratio of the reference over a method (``> x`` when the reference never got there)."""
    if not math.isfinite(cycles):
        return {"value": None, "lower_bound": False, "text": "n/a (method never reached the target)"}
    if not math.isfinite(ref_cycles):
        lb = ref_budget / cycles
        return {"value": lb, "lower_bound": True, "text": f"> {lb:.2f}"}
    return {"value": ref_cycles / cycles, "lower_bound": False, "text": f"{ref_cycles / cycles:.2f}"}


#: Table I: two picked morphologies differ by at least this much in some leg scale (a fraction of its range).
MIN_MORPHOLOGY_GAP = 0.1


def best_pairs(
    groups: dict[str, list[RunCurves]],
    n: int = 4,
    methods: Sequence[str] | None = None,
    min_gap: float = MIN_MORPHOLOGY_GAP,
    bounds: Sequence[tuple[float, float]] = ((0.7, 1.4),) * 3,
) -> list[dict[str, Any]]:
    """The ``n`` best robots (morphology with its best controller) across runs, for Table I.

    Picked greedily by ``R*``, skipping a robot whose leg scales are all within ``min_gap`` of a range of
    an already picked one: a batch BO's later wafers hold near-copies of its best robot, and
    transplanting controllers between near-copies says nothing about morphology-specific gaits.

    Args:
        groups: Output of :func:`group_runs`.
        n: How many.
        methods: Restrict to these methods (default all).
        min_gap: Minimum max-norm distance between picked morphologies, as a fraction of each range.
        bounds: ``(low, high)`` of each morphology parameter.

    Returns:
        Dicts ``{"method", "seed", "robot", "cycle", "theta_m", "theta_c", "reward"}``, best first.
    """
    lo = np.array([b[0] for b in bounds])
    span = np.array([b[1] - b[0] for b in bounds])
    cands = []
    for m, runs in groups.items():
        if methods is not None and m not in methods:
            continue
        for c in runs:
            for rb in c.robots:
                if math.isfinite(rb.score):
                    cands.append((rb.score, m, c.seed, rb))
    cands.sort(key=lambda t: -t[0])
    picked: list[tuple[float, str, int, Robot]] = []
    for cand in cands:
        u = (cand[3].theta_m - lo) / span
        if all(np.max(np.abs(u - (p[3].theta_m - lo) / span)) >= min_gap for p in picked):
            picked.append(cand)
        if len(picked) == n:
            break
    return [
        {
            "method": m,
            "seed": seed,
            "robot": rb.index,
            "cycle": rb.cycle,
            "theta_m": rb.theta_m.tolist(),
            "theta_c": rb.theta_c_best.tolist(),
            "reward": score,
        }
        for score, m, seed, rb in picked
    ]


def cross_table(R: np.ndarray) -> np.ndarray:
    """Table I: ``100 (R[i, j] - R[j, j]) / R[j, j]`` (rows controllers i, columns morphologies j).

    Args:
        R: ``(n, n)`` rewards, ``R[i, j]`` = reward of controller ``i`` on morphology ``j``.

    Returns:
        ``(n, n)`` percentages, NaN on the diagonal (and where ``R[j, j] <= 0``).
    """
    R = np.asarray(R, dtype=float)
    diag = np.diag(R)
    with np.errstate(all="ignore"):
        T = 100.0 * (R - diag[None, :]) / diag[None, :]
    T[:, diag <= 0] = np.nan
    np.fill_diagonal(T, np.nan)
    return T


def jsonable(obj: Any) -> Any:
    """Recursively turn arrays into lists, NaN into None and inf into ``"inf"``/``"-inf"``."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        if math.isnan(v):
            return None
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    return obj
