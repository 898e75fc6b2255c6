"""The methods of the paper comparison, driven in-process on the optimizer engine (docs/algorithm.md §3, §4, §6).

Every method is a loop over the *same* engine the service and the workers use (one implementation of
each algorithm): :func:`optimizer.propose_wafer` for the morphology batch BO, :class:`optimizer.ControllerSearch`
for a robot's controller BO, and the joint-space baselines :class:`optimizer.StandardBo`,
:class:`optimizer.CmaEs` and :class:`optimizer.RandomSearch`. Only the *schedule* lives here:

``hpc-bbo-contextual``
    Algorithm 1 of the paper: wafer 1 is an initial design of ``K`` morphologies; each robot of a wafer
    is tuned in turn (k = 1..K) with one controller GP over ``[theta_c, theta_m]`` shared by the whole
    campaign, so robot k starts from every earlier robot's trials; ``n_ctrl_init`` random controllers are
    run once, by the first robot. ``R*`` of a robot is the best of its model-based trials (the controller search of
    docs/robust-search.md: Thompson sampling in a trust region by default); the morphology GP
    is fitted on ``(theta_m, R*)`` and proposes the next wafer by GP-UCB with hallucinated observations.
``hpc-bbo``
    The non-contextual variant: a fresh controller GP per robot (``n_ctrl_init`` random controllers,
    then ``n_ctrl_iters`` model-based trials each).
``hpc-bbo-contextual-parallel``
    The workers' schedule: the ``K`` robots of a wafer are tuned at the same time, trials interleaved
    round-robin, and every ``share_every`` rounds each robot's search is told its siblings' new trials
    (as a worker polls ``GET /campaigns/{id}/trials?after=``). Earlier wafers' trials are all known.
``standard-bo`` / ``cma-es`` / ``random``
    One optimiser over the joint 11-d box ``[theta_c (8), theta_m (3)]``; each evaluation is a new
    robot: one cycle = one morphology = one experiment (docs/algorithm.md §6).

Every evaluation is reported to a ``record`` callback as one row (:class:`RunLog`). Seeds: the morphology stream
``[seed, 0]`` and the per-robot controller streams ``[seed, 1, robot]`` are shared by the three HPC-BBO
variants (the same first wafer, the same random controllers), the baselines draw from ``[seed, 2]``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from fabloop.bench.compare_presets import BASELINE_METHODS, HPC_METHODS, Preset

#: ``evaluate(theta_m (3,), theta_c (8,)) -> {"reward", "dx", "dy", "saturation_fraction", "fell_over", "wall_s"}``.
EvaluateFn = Callable[[np.ndarray, np.ndarray], dict[str, Any]]


class Snap(Protocol):
    """Where a resumed HPC-BBO run takes the logged points (``compare_run.ReplayingEvaluator``).

    Another machine's BLAS can round a proposal differently in the last bits; a model fit and an
    acquisition maximiser amplify that (measured: 1e-15 at the first model-based trial, 8e-8 ten trials
    later). Telling the optimiser the *logged* point of a proposal that differs from it by less than a
    physically meaningless tolerance keeps it on the logged run, so the replay reaches the end of the
    logged prefix instead of re-simulating from the first rounding difference.
    """

    def wafer(self, cycle: int, wafer: np.ndarray) -> np.ndarray:
        """The wafer's morphologies, each replaced by the logged one of its slot when within tolerance."""
        ...

    def controller(self, theta_m: np.ndarray, theta_c: np.ndarray) -> np.ndarray:
        """The proposed controller, replaced by the next logged one when within tolerance."""
        ...


class _NoSnap:
    """A fresh run: every proposal is taken as it is."""

    def wafer(self, cycle: int, wafer: np.ndarray) -> np.ndarray:
        return wafer

    def controller(self, theta_m: np.ndarray, theta_c: np.ndarray) -> np.ndarray:
        return theta_c


#: Receives each evaluation row (a JSON-ready dict) as soon as it is made.
RecordFn = Callable[[dict[str, Any]], None]
#: The simulator's credibility figures (``sim.credibility.FIGURE_NAMES``), copied into a row when the
#: evaluator's result has them, so a run directory can be audited without re-simulating it.
ROW_FIGURES: tuple[str, ...] = (
    "airborne_fraction",
    "power_peak_w",
    "power_mean_w",
    "stance_slip_m_s",
    "body_speed_m_s",
    "slip_ratio",
    "noslip_bound_m",
    "noslip_ratio",
    "pitch_peak_deg",
    "roll_peak_deg",
    "contact_force_peak_bw",
)


class HpcBudget(Protocol):
    """The budget fields an HPC-BBO campaign reads (a :class:`Preset` has them; so does the suite's)."""

    @property
    def n_wafers(self) -> int: ...
    @property
    def wafer_size(self) -> int: ...
    @property
    def n_ctrl_iters(self) -> int: ...
    @property
    def n_ctrl_init(self) -> int: ...
    @property
    def share_every(self) -> int: ...


@dataclass
class _Trial:
    """One controller trial, kept for contextual sharing."""

    theta_m: np.ndarray
    theta_c: np.ndarray
    reward: float


class RunLog:
    """Numbers the evaluations of one run and turns them into rows (one per evaluation, the fields of :meth:`add`).

    Args:
        method: Method name.
        seed: Seed of the run.
        record: Callback receiving each row.
    """

    def __init__(self, method: str, seed: int, record: RecordFn) -> None:
        self.method = method
        self.seed = seed
        self.run_id = f"{method}/seed{seed}"
        self._record = record
        self.n_experiments = 0

    def add(
        self,
        *,
        cycle: int,
        morphology_index: int,
        slot: int,
        trial: int,
        theta_m: np.ndarray,
        theta_c: np.ndarray,
        phase: str,
        scored: bool,
        result: dict[str, Any],
        ask_s: float,
    ) -> None:
        """Emit one row.

        Args:
            cycle: Fabrication cycle, 1-based (HPC-BBO: the wafer; baselines: the evaluation).
            morphology_index: Robot (morphology) index within the run, 0-based, in fabrication order.
            slot: Slot of the robot on its wafer (0 for the baselines).
            trial: Trial index on that robot, 0-based.
            theta_m: ``(3,)`` morphology, physical units.
            theta_c: ``(8,)`` controller, physical units.
            phase: ``init`` (random design), ``bo`` (model-based), ``es`` (CMA-ES) or ``random``.
            scored: Whether the trial counts towards the robot's ``R*`` (HPC-BBO: model-based phase only, docs/algorithm.md §4).
            result: The evaluator's outcome (its :data:`ROW_FIGURES`, when present, go into the row).
            ask_s: Wall time the optimiser took to propose this trial, s.
        """
        row = {
            "run_id": self.run_id,
            "seed": self.seed,
            "method": self.method,
            "cycle": cycle,
            "morphology_index": morphology_index,
            "slot": slot,
            "trial": trial,
            "experiment_index": self.n_experiments,
            "theta_c": [float(v) for v in theta_c],
            "theta_m": [float(v) for v in theta_m],
            "reward": float(result["reward"]),
            "phase": phase,
            "scored": bool(scored),
            "dx": float(result["dx"]),
            "dy": float(result["dy"]),
            "saturation": float(result["saturation_fraction"]),
            "fell_over": bool(result["fell_over"]),
            "wall_s": float(result["wall_s"]),
            "ask_s": float(ask_s),
        }
        row.update({k: float(result[k]) for k in ROW_FIGURES if k in result})
        self.n_experiments += 1
        self._record(row)


def run_method(
    method: str,
    seed: int,
    preset: Preset,
    evaluate: EvaluateFn,
    record: RecordFn,
    *,
    snap: Snap | None = None,
) -> None:
    """Run one (method, seed) of the comparison to its budget.

    Args:
        method: One of :data:`~fabloop.bench.compare_presets.METHODS`.
        seed: Seed of the run (all randomness derives from it).
        preset: The budgets.
        evaluate: The evaluator (the PyBullet hexapod, or a replay of logged results).
        record: Callback receiving each evaluation row.
        snap: A resumed run's logged points (HPC-BBO methods; the baselines replay exactly or not at all).

    Raises:
        ValueError: on an unknown method.
    """
    log = RunLog(method, seed, record)
    if method in HPC_METHODS:
        _run_hpc(method, seed, preset, evaluate, log, snap=snap or _NoSnap())
    elif method in BASELINE_METHODS:
        _run_baseline(method, seed, preset, evaluate, log)
    else:
        raise ValueError(f"unknown method {method!r}")


def run_hpc_campaign(
    method: str,
    seed: int,
    budget: HpcBudget,
    evaluate: EvaluateFn,
    record: RecordFn,
    *,
    controller_space: Any,
    morphology_space: Any,
) -> None:
    """One HPC-BBO campaign (any of :data:`HPC_METHODS`) on arbitrary spaces, the schedule of ``compare``.

    The same loop as :func:`run_method` runs on the hexapod, with the given spaces instead of the
    paper's; the benchmark suite (:mod:`fabloop.bench.suite_run`) drives it on its test functions.

    Args:
        method: ``hpc-bbo-contextual``, ``hpc-bbo`` or ``hpc-bbo-contextual-parallel``.
        seed: Seed of the run (the streams are those of :func:`run_method`).
        budget: Wafers, robots per wafer, controller iterations and random initial controllers.
        evaluate: ``(theta_m, theta_c) -> result`` (the keys of :data:`EvaluateFn`).
        record: Callback receiving each evaluation row.
        controller_space: :class:`optimizer.Space` of the controller.
        morphology_space: :class:`optimizer.Space` of the morphology.

    Raises:
        ValueError: on a method that is not an HPC-BBO variant.
    """
    if method not in HPC_METHODS:
        raise ValueError(f"{method!r} is not an HPC-BBO method ({', '.join(sorted(HPC_METHODS))})")
    spaces = (controller_space, morphology_space)
    _run_hpc(method, seed, budget, evaluate, RunLog(method, seed, record), spaces=spaces)


def _paper_spaces() -> tuple[Any, Any]:
    from optimizer import PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE

    return PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE


# -- HPC-BBO -------------------------------------------------------------------------------------------------
def _controller_search(
    preset: HpcBudget,
    seed: int,
    robot: int,
    theta_m: np.ndarray,
    contextual: bool,
    warm_start: Any = None,
    *,
    spaces: tuple[Any, Any],
) -> Any:
    """A robot's :class:`optimizer.ControllerSearch` (contextual: warm-started from the previous robot's fit)."""
    from optimizer import ControllerSearch, UcbSettings

    return ControllerSearch(
        controller_space=spaces[0],
        morphology_space=spaces[1],
        morphology=theta_m,
        contextual=contextual,
        n_init=preset.n_ctrl_init,
        ucb=UcbSettings(),
        rng=np.random.default_rng([seed, 1, robot]),
        warm_start=warm_start if contextual else None,
    )


def _step(
    search: Any,
    theta_m: np.ndarray,
    evaluate: EvaluateFn,
    log: RunLog,
    *,
    cycle: int,
    robot: int,
    slot: int,
    trial: int,
    snap: Snap,
) -> tuple[np.ndarray, float, bool]:
    """One ask -> evaluate -> tell on one robot; returns ``(theta_c, reward, was_bo_phase)``."""
    is_bo = not search.in_random_phase()
    t0 = time.perf_counter()
    theta_c = snap.controller(theta_m, np.asarray(search.ask(), dtype=float))
    ask_s = time.perf_counter() - t0
    result = evaluate(theta_m, theta_c)
    search.tell(theta_c, float(result["reward"]))
    log.add(
        cycle=cycle,
        morphology_index=robot,
        slot=slot,
        trial=trial,
        theta_m=theta_m,
        theta_c=theta_c,
        phase="bo" if is_bo else "init",
        scored=is_bo,
        result=result,
        ask_s=ask_s,
    )
    return theta_c, float(result["reward"]), is_bo


def _run_hpc(
    method: str,
    seed: int,
    preset: HpcBudget,
    evaluate: EvaluateFn,
    log: RunLog,
    *,
    spaces: tuple[Any, Any] | None = None,
    snap: Snap | None = None,
) -> None:
    from optimizer import UcbSettings, propose_wafer

    spaces = spaces if spaces is not None else _paper_spaces()
    snap = snap or _NoSnap()
    morphology_space = spaces[1]
    contextual = method != "hpc-bbo"
    rng_morph = np.random.default_rng([seed, 0])
    d_m = morphology_space.dim
    X_done = np.zeros((0, d_m))
    y_done = np.zeros(0)
    campaign: list[_Trial] = []  # every trial so far (the shared contextual data)
    hyper: Any = None  # the latest contextual GP hyperparameters (warm start of the next robot's fit)
    robot = 0
    for w in range(preset.n_wafers):
        wafer = np.asarray(
            propose_wafer(
                space=morphology_space,
                X_done=X_done,
                y_done=y_done,
                K=preset.wafer_size,
                rng=rng_morph,
                init_design="sobol",
                ucb=UcbSettings(),
            ),
            dtype=float,
        )
        wafer = snap.wafer(w + 1, wafer)
        robots = list(range(robot, robot + len(wafer)))
        if method == "hpc-bbo-contextual-parallel":
            scores, trials, hyper = _tune_wafer_parallel(
                preset, seed, w + 1, robots, wafer, campaign, hyper, evaluate, log, spaces=spaces, snap=snap
            )
        else:
            scores, trials = [], []
            for slot, (r, theta_m) in enumerate(zip(robots, wafer)):
                search = _controller_search(preset, seed, r, theta_m, contextual, hyper, spaces=spaces)
                if contextual:
                    _tell_shared(search, campaign + trials)
                best, own = _tune_robot(
                    preset, search, theta_m, evaluate, log, cycle=w + 1, robot=r, slot=slot, snap=snap
                )
                if contextual and search.hyperparameters is not None:
                    hyper = search.hyperparameters
                scores.append(best)
                trials.extend(own)
        campaign.extend(trials)
        X_done = np.vstack([X_done, wafer])
        y_done = np.concatenate([y_done, np.asarray(scores, dtype=float)])
        robot += len(wafer)


def _tell_shared(search: Any, trials: list[_Trial]) -> None:
    """Tell a contextual search other robots' trials (one batched call per morphology)."""
    if not trials:
        return
    X = np.array([t.theta_c for t in trials])
    M = np.array([t.theta_m for t in trials])
    y = np.array([t.reward for t in trials])
    search.tell(X, y, morphology=M)


def _tune_robot(
    preset: HpcBudget,
    search: Any,
    theta_m: np.ndarray,
    evaluate: EvaluateFn,
    log: RunLog,
    *,
    cycle: int,
    robot: int,
    slot: int,
    snap: Snap,
) -> tuple[float, list[_Trial]]:
    """Tune one robot to ``n_ctrl_iters`` model-based trials; returns ``(R*, its trials)``."""
    trials: list[_Trial] = []
    best = -np.inf
    n_bo = 0
    while n_bo < preset.n_ctrl_iters:
        theta_c, y, is_bo = _step(
            search, theta_m, evaluate, log, cycle=cycle, robot=robot, slot=slot, trial=len(trials), snap=snap
        )
        trials.append(_Trial(theta_m, theta_c, y))
        if is_bo:
            n_bo += 1
            best = max(best, y)
    return float(best), trials


def _tune_wafer_parallel(
    preset: HpcBudget,
    seed: int,
    cycle: int,
    robots: list[int],
    wafer: np.ndarray,
    campaign: list[_Trial],
    hyper: Any,
    evaluate: EvaluateFn,
    log: RunLog,
    *,
    spaces: tuple[Any, Any],
    snap: Snap,
) -> tuple[list[float], list[_Trial], Any]:
    """Tune the robots of one wafer together, round-robin, sharing new trials every ``share_every`` rounds.

    Returns:
        ``(R* per robot, the wafer's trials, the hyperparameters to warm-start the next wafer)``.
    """
    K = len(robots)
    searches = []
    for r, theta_m in zip(robots, wafer):
        search = _controller_search(preset, seed, r, theta_m, True, hyper, spaces=spaces)
        _tell_shared(search, campaign)
        searches.append(search)
    unshared: list[list[_Trial]] = [[] for _ in range(K)]  # siblings' trials robot k has not been told
    own: list[list[_Trial]] = [[] for _ in range(K)]
    n_bo = [0] * K
    best = [-np.inf] * K
    rounds = 0
    while min(n_bo) < preset.n_ctrl_iters:
        for k in range(K):
            if n_bo[k] >= preset.n_ctrl_iters:
                continue
            theta_c, y, is_bo = _step(
                searches[k],
                wafer[k],
                evaluate,
                log,
                cycle=cycle,
                robot=robots[k],
                slot=k,
                trial=len(own[k]),
                snap=snap,
            )
            trial = _Trial(wafer[k], theta_c, y)
            own[k].append(trial)
            for j in range(K):
                if j != k:
                    unshared[j].append(trial)
            if is_bo:
                n_bo[k] += 1
                best[k] = max(best[k], y)
        rounds += 1
        if rounds % preset.share_every == 0:
            for j in range(K):
                _tell_shared(searches[j], unshared[j])
                unshared[j].clear()
    trials = [t for k in range(K) for t in own[k]]
    last = searches[-1].hyperparameters
    return [float(b) for b in best], trials, last if last is not None else hyper


# -- joint-space baselines -----------------------------------------------------------------------------------
def _run_baseline(method: str, seed: int, preset: Preset, evaluate: EvaluateFn, log: RunLog) -> None:
    from optimizer import (
        PAPER_CONTROLLER_SPACE,
        PAPER_MORPHOLOGY_SPACE,
        CmaEs,
        RandomSearch,
        StandardBo,
        UcbSettings,
    )

    joint = PAPER_CONTROLLER_SPACE.concat(PAPER_MORPHOLOGY_SPACE)
    d_c = PAPER_CONTROLLER_SPACE.dim
    rng = np.random.default_rng([seed, 2])
    if method == "standard-bo":
        opt: Any = StandardBo(joint, rng, n_init=preset.standard_bo_init, ucb=UcbSettings())
    elif method == "cma-es":
        opt = CmaEs(joint, rng)
    else:
        opt = RandomSearch(joint, rng)
    for i in range(preset.baseline_evals):
        if method == "standard-bo":
            phase = "init" if i < preset.standard_bo_init else "bo"
        else:
            phase = "es" if method == "cma-es" else "random"
        t0 = time.perf_counter()
        x = np.asarray(opt.ask(), dtype=float)
        ask_s = time.perf_counter() - t0
        theta_c, theta_m = x[:d_c], x[d_c:]
        result = evaluate(theta_m, theta_c)
        opt.tell(x, float(result["reward"]))
        log.add(
            cycle=i + 1,
            morphology_index=i,
            slot=0,
            trial=0,
            theta_m=theta_m,
            theta_c=theta_c,
            phase=phase,
            scored=True,
            result=result,
            ask_s=ask_s,
        )
