"""``fabloop bench optimizer``: speed of the controller and wafer proposals at campaign scale, and what the
bounded training set costs in accuracy against an exact GP.

Synthetic campaign data come from a smooth contextual test function over controller (8) x morphology (3)
in the unit cube whose best controller moves with the morphology (:func:`campaign_reward`); each
synthetic robot has 50 trials that start random and close in on its optimum, like a BO run.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from typing import Any

import typer

#: Campaign sizes (trials) of the speed sweep: up to 21 wafers x 5 robots x 50 trials.
FULL_SIZES = (50, 250, 1000, 2500, 5250)
QUICK_SIZES = (50, 250, 1000)
TRIALS_PER_ROBOT = 50
TARGET_SUGGEST_P50_S = 0.2
TARGET_REFIT_S = 5.0


def register(app: typer.Typer) -> None:
    """Add this benchmark's commands to ``fabloop bench``."""

    @app.command("optimizer")
    def optimizer_bench(
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
        quick: bool = typer.Option(
            False, "--quick", help="Smaller sizes (up to 1,000 trials), a few seconds."
        ),
        seed: int = typer.Option(0, help="Seed of the synthetic campaigns and of the optimizer."),
    ) -> None:
        """Time ControllerSearch.ask/refit from 50 to 5,250 campaign trials and propose_wafer; compare the
        bounded contextual model with an exact GP."""
        from fabloop._threads import pin_threads

        pin_threads(1)
        result = run(quick=quick, seed=seed, progress=not json_out)
        if json_out:
            typer.echo(json.dumps(result))
        else:
            _print_table(result)


# -- the synthetic problem ------------------------------------------------------------------------------
def _problem_constants() -> tuple[Any, Any, Any]:
    import numpy as np

    rng = np.random.default_rng(12345)  # the test function is fixed, whatever the benchmark seed
    return rng.normal(0.0, 1.0, (3, 8)), rng.uniform(0.0, 2.0, 8), rng.uniform(0.5, 1.5, 8)


def best_controller(u_m: Any) -> Any:
    """``(n, 8)`` optimal unit controllers of ``(n, 3)`` unit morphologies (smooth in the morphology)."""
    import numpy as np

    A, b, _ = _problem_constants()
    return 0.5 + 0.25 * np.sin(np.pi * (np.atleast_2d(u_m) @ A) / 2.0 + b)


def best_reward(u_m: Any) -> Any:
    """``(n,)`` reward of the optimal controller: the morphology's quality."""
    import numpy as np

    m = np.atleast_2d(u_m)
    return 1.0 + 0.5 * np.sin(2.0 * np.pi * m[:, 0]) * np.cos(np.pi * m[:, 1]) + 0.3 * m[:, 2]


def campaign_reward(u_c: Any, u_m: Any) -> Any:
    """``(n,)`` rewards of unit controllers ``(n, 8)`` on unit morphologies ``(n, 3)``.

    ``best_reward(m) - sum_i w_i (u_i - c*_i)^2 - 0.05 sum_i (1 - cos(4 pi (u_i - c*_i)))``: maximal
    (= ``best_reward``) at ``c*(m)`` = :func:`best_controller`, with ripples.
    """
    import numpy as np

    _, _, w = _problem_constants()
    diff = np.atleast_2d(u_c) - best_controller(u_m)
    return best_reward(u_m) - (w * diff**2).sum(1) - 0.05 * (1.0 - np.cos(4.0 * np.pi * diff)).sum(1)


def synthetic_campaign(n: int, rng: Any) -> tuple[Any, Any, Any]:
    """``n`` trials of ``ceil(n / 50)`` robots: unit controllers ``(n, 8)``, morphologies ``(n, 3)``, rewards.

    Each robot's trials start uniform (5) then concentrate on its optimum with a spread shrinking from
    0.3 to 0.03, as a BO run would.
    """
    import numpy as np

    n_robots = -(-n // TRIALS_PER_ROBOT)
    morph = rng.random((n_robots, 3))
    Uc, Um = [], []
    for r in range(n_robots):
        k = min(TRIALS_PER_ROBOT, n - r * TRIALS_PER_ROBOT)
        c_star = best_controller(morph[r])[0]
        spread = np.geomspace(0.3, 0.03, TRIALS_PER_ROBOT)[:k, None]
        pts = np.clip(c_star + spread * rng.standard_normal((k, 8)), 0.0, 1.0)
        pts[: min(5, k)] = rng.random((min(5, k), 8))
        Uc.append(pts)
        Um.append(np.repeat(morph[r][None, :], k, axis=0))
    Uc_all, Um_all = np.vstack(Uc), np.vstack(Um)
    y = campaign_reward(Uc_all, Um_all) + 0.01 * rng.standard_normal(n)
    return Uc_all, Um_all, y


def _new_search(morph_unit: Any, rng: Any, Uc: Any, Um: Any, y: Any) -> Any:
    from optimizer import PAPER_CONTROLLER_SPACE as C
    from optimizer import PAPER_MORPHOLOGY_SPACE as M
    from optimizer import ControllerSearch

    search = ControllerSearch(
        controller_space=C, morphology_space=M, morphology=M.from_unit(morph_unit), contextual=True, rng=rng
    )
    if len(y):
        search.tell(C.from_unit(Uc), y, morphology=M.from_unit(Um))
    return search


# -- the measurements ---------------------------------------------------------------------------------------
def _suggest_timing(n: int, rng: Any, n_asks: int) -> dict[str, Any]:
    """Robot start (first refit, 1 warm + 4 random starts) then ``n_asks`` ask/tell cycles."""
    import numpy as np

    from optimizer import PAPER_CONTROLLER_SPACE as C

    Uc, Um, y = synthetic_campaign(n, rng)
    m_new = rng.random(3)
    search = _new_search(m_new, rng, Uc, Um, y)
    t0, c0 = time.perf_counter(), time.process_time()
    search.refit()
    refit_s, refit_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    ask_s: list[float] = []
    periodic: list[float] = []
    cpu_s: list[float] = []
    for _ in range(n_asks):
        due = search.refit_due
        t0, c0 = time.perf_counter(), time.process_time()
        x = search.ask()
        dt = time.perf_counter() - t0
        cpu_s.append(time.process_time() - c0)
        (periodic if due else ask_s).append(dt)
        search.tell(x, float(campaign_reward(C.to_unit(x)[None, :], m_new[None, :])[0]))
    all_s = sorted(ask_s + periodic)
    info = search.model_info()
    return {
        "n": n,
        "suggest_p50_s": round(statistics.median(all_s), 4),
        "suggest_p90_s": round(float(np.quantile(all_s, 0.9)), 4),
        "suggest_max_s": round(max(all_s), 4),
        "suggest_between_refits_p50_s": round(statistics.median(ask_s), 4) if ask_s else None,
        "ask_with_periodic_refit_s": round(statistics.mean(periodic), 4) if periodic else None,
        "refit_s": round(refit_s, 3),
        # CPU time of this process (BLAS pinned to one thread): what the wall time would be on an idle
        # core, so the figures stay comparable on a shared machine.
        "suggest_p50_cpu_s": round(statistics.median(cpu_s), 4),
        "refit_cpu_s": round(refit_cpu_s, 3),
        "n_asks": n_asks,
        "n_model_points": info["n_model_points"],
        "n_fit_points": info["n_fit_points"],
    }


def _wafer_timing(rng: Any, n_points: int = 100) -> float:
    """``propose_wafer`` (K = 5, 3 dims) on ``n_points`` finished robots, seconds."""
    from optimizer import PAPER_MORPHOLOGY_SPACE as M
    from optimizer import propose_wafer

    U = rng.random((n_points, 3))
    y = best_reward(U) + 0.02 * rng.standard_normal(n_points)
    t0 = time.perf_counter()
    wafer = propose_wafer(space=M, X_done=M.from_unit(U), y_done=y, K=5, rng=rng, X_pending=None)
    if wafer.shape != (5, 3):
        raise RuntimeError(f"propose_wafer returned shape {wafer.shape}")
    return time.perf_counter() - t0


def _argmax_at(gp: Any, m_new: Any, rng: Any, acq: Any | None) -> Any:
    """Unit controller ``(8,)`` maximising ``acq`` (default: the posterior mean) at morphology ``m_new``."""
    import numpy as np

    from optimizer import maximize_acquisition

    if acq is None:

        def acq(P: Any) -> Any:
            return gp.predict_mean(P)

        def grad(P: Any) -> Any:
            mean, _, dmean, _ = gp.predict_with_grad(P)
            return mean, dmean
    else:
        grad = acq.value_and_grad
    fixed = {8 + j: float(v) for j, v in enumerate(m_new)}
    seeds = gp.X_train_[np.argsort(-gp.y_train_)[:5]]
    return maximize_acquisition(acq, 11, rng, fixed=fixed, x_seeds=seeds, f_grad=grad)[:8]


def _bounded_vs_exact(n: int, rng: Any, n_own: int, n_cases: int, fit_exact: bool) -> dict[str, Any]:
    """Bounded contextual model vs an exact GP on all ``n`` campaign trials plus the robot's own.

    For each case (a new morphology with ``n_own`` own trials): RMSE between the two posterior means at
    held-out controllers of that morphology (half uniform, half near its optimum), each model's RMSE to
    the truth, and the true regret of each model's next UCB suggestion and of its posterior-mean argmax.
    The exact GP either reuses the bounded model's hyperparameters or refits them (one warm-started
    L-BFGS-B run, 25 iterations) on all points.
    """
    import numpy as np

    from optimizer import PAPER_CONTROLLER_SPACE as C
    from optimizer import GaussianProcess, GpFitSettings, beta
    from optimizer.acquisition import UcbAcquisition

    rows = []
    for _ in range(n_cases):
        Uc, Um, y = synthetic_campaign(n, rng)
        m_new = rng.random(3)
        search = _new_search(m_new, rng, Uc, Um, y)
        for _ in range(n_own):  # a robot part-way through its tuning
            x = search.ask()
            search.tell(x, float(campaign_reward(C.to_unit(x)[None, :], m_new[None, :])[0]))
        bounded = search.refit()
        own_X, own_y = search.own_trials()
        own_U = C.to_unit(own_X)
        X_all = np.vstack([np.hstack([Uc, Um]), np.hstack([own_U, np.repeat(m_new[None, :], len(own_U), 0)])])
        y_all = np.concatenate([y, own_y])
        t0 = time.perf_counter()
        exact = GaussianProcess(bounded.hyperparameters, settings=GpFitSettings(n_restarts=0, maxiter=25))
        exact.fit(X_all, y_all, optimize=fit_exact)
        exact_fit_s = time.perf_counter() - t0

        c_star = best_controller(m_new)[0]
        held = np.vstack([rng.random((100, 8)), np.clip(c_star + 0.1 * rng.standard_normal((100, 8)), 0, 1)])
        H = np.hstack([held, np.repeat(m_new[None, :], len(held), 0)])
        truth = campaign_reward(held, np.repeat(m_new[None, :], len(held), 0))
        mb, mx = bounded.predict_mean(H), exact.predict_mean(H)

        def regret(u: Any, m: Any = m_new) -> float:
            return float(best_reward(m)[0] - campaign_reward(u[None, :], m[None, :])[0])

        ucb_exact = UcbAcquisition(exact, beta(exact.n_train, 8, search.ucb))
        rows.append(
            {
                "mean_rmse_bounded_vs_exact": float(np.sqrt(np.mean((mb - mx) ** 2))),
                "truth_std": float(np.std(truth)),
                "rmse_to_truth_bounded": float(np.sqrt(np.mean((mb - truth) ** 2))),
                "rmse_to_truth_exact": float(np.sqrt(np.mean((mx - truth) ** 2))),
                "ucb_next_regret_bounded": regret(C.to_unit(search.ask())),
                "ucb_next_regret_exact": regret(_argmax_at(exact, m_new, rng, ucb_exact)),
                "mean_argmax_regret_bounded": regret(_argmax_at(bounded, m_new, rng, None)),
                "mean_argmax_regret_exact": regret(_argmax_at(exact, m_new, rng, None)),
                "exact_fit_s": exact_fit_s,
                "n_model_points_bounded": bounded.n_train,
                "n_points_exact": exact.n_train,
            }
        )
    out: dict[str, Any] = {
        "n": n,
        "n_own": n_own,
        "n_cases": n_cases,
        "exact_hyperparameters": "refit on all points (warm start from the bounded model, 25 L-BFGS-B iterations)"
        if fit_exact
        else "same as the bounded model",
    }
    for key in rows[0]:
        vals = [r[key] for r in rows]
        out[key] = round(statistics.median(vals), 4) if isinstance(vals[0], float) else vals[0]
    return out


def run(*, quick: bool = False, seed: int = 0, progress: bool = True) -> dict[str, Any]:
    """Run the benchmark and return its JSON-ready result."""
    import numpy as np

    from optimizer import ControllerSearchSettings

    rng = np.random.default_rng(seed)
    sizes = QUICK_SIZES if quick else FULL_SIZES
    n_asks = 6 if quick else 15
    steps = [*(f"controller suggest, n={n}" for n in sizes), "wafer propose", "bounded vs exact"]
    result: dict[str, Any] = {"quick": quick, "seed": seed}
    with _progress(progress) as bar:
        task = bar.add_task("bench optimizer", total=len(steps)) if bar else None
        rows = []
        for n, label in zip(sizes, steps):
            if bar:
                bar.update(task, description=label)
            rows.append(_suggest_timing(n, rng, n_asks))
            if bar:
                bar.advance(task)
        result["controller_suggest"] = rows
        if bar:
            bar.update(task, description="wafer propose")
        result["wafer_propose_s"] = round(statistics.median(_wafer_timing(rng) for _ in range(3)), 4)
        if bar:
            bar.advance(task)
            bar.update(task, description="bounded vs exact")
        result["bounded_vs_exact"] = _bounded_vs_exact(
            1000 if quick else 1500, rng, n_own=10, n_cases=1 if quick else 3, fit_exact=not quick
        )
        if bar:
            bar.advance(task)
    worst = max(rows, key=lambda r: r["n"])
    result["load_average_1min"] = _load_average()
    result["targets"] = {
        "suggest_p50_s": TARGET_SUGGEST_P50_S,
        "refit_s": TARGET_REFIT_S,
        "suggest_p50_met": all(r["suggest_p50_s"] <= TARGET_SUGGEST_P50_S for r in rows),
        "refit_met": all(r["refit_s"] <= TARGET_REFIT_S for r in rows),
        "suggest_p50_cpu_met": all(r["suggest_p50_cpu_s"] <= TARGET_SUGGEST_P50_S for r in rows),
        "refit_cpu_met": all(r["refit_cpu_s"] <= TARGET_REFIT_S for r in rows),
        "largest_n": worst["n"],
    }
    result["settings"] = ControllerSearchSettings().to_dict()
    return result


def _load_average() -> float | None:
    """1-minute load average (the machine is shared: context for the wall times), if known."""
    import os

    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


class _NoProgress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _progress(enabled: bool) -> Any:
    if not enabled:
        return _NoProgress()
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=Console(file=sys.stderr)
    )


def _print_table(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title="ControllerSearch (contextual, 11 dims)")
    for col in (
        "n trials",
        "ask p50 s",
        "ask p90 s",
        "ask max s",
        "refit s",
        "ask p50 cpu s",
        "refit cpu s",
        "model pts",
        "fit pts",
    ):
        table.add_column(col, justify="right")
    for r in result["controller_suggest"]:
        table.add_row(
            str(r["n"]),
            f"{r['suggest_p50_s']:.3f}",
            f"{r['suggest_p90_s']:.3f}",
            f"{r['suggest_max_s']:.3f}",
            f"{r['refit_s']:.2f}",
            f"{r['suggest_p50_cpu_s']:.3f}",
            f"{r['refit_cpu_s']:.2f}",
            str(r["n_model_points"]),
            str(r["n_fit_points"]),
        )
    console.print(table)
    console.print(f"propose_wafer (K=5, 3 dims, 100 robots): {result['wafer_propose_s']:.3f} s")
    bve = result["bounded_vs_exact"]
    console.print(f"bounded vs exact (n={bve['n']}, medians over {bve['n_cases']} cases):")
    for key, value in bve.items():
        if key not in ("n", "n_cases"):
            console.print(f"  {key}: {value}")
    t = result["targets"]
    console.print(
        f"targets: ask p50 <= {t['suggest_p50_s']} s: {'met' if t['suggest_p50_met'] else 'MISSED'}; "
        f"refit <= {t['refit_s']} s: {'met' if t['refit_met'] else 'MISSED'} "
        f"(CPU time: {'met' if t['suggest_p50_cpu_met'] else 'MISSED'}, "
        f"{'met' if t['refit_cpu_met'] else 'MISSED'}; load average {result['load_average_1min']})"
    )
