"""The methods of the benchmark suite, each run as the paper's campaign on one test function.

A campaign is ``n_wafers`` wafers of ``wafer_size`` robots; the morphology level of the method
proposes a wafer's morphologies, each robot then gets ``trials`` controller experiments (in turn), its
score is the best of them, and the morphology level learns from (morphology, score) pairs.

``hpc-bbo-contextual`` / ``hpc-bbo`` / ``hpc-bbo-contextual-parallel``
    The engine's loop of ``fabloop bench compare`` (:func:`fabloop.bench.compare_methods.run_hpc_campaign`):
    :func:`optimizer.propose_wafer` for the wafers, :class:`optimizer.ControllerSearch` per robot. The
    non-contextual variant runs ``n_init`` random controllers then ``trials - n_init`` GP-UCB ones per
    robot; the contextual ones ``trials`` GP-UCB trials per robot plus ``n_init`` random controllers
    once, on the first robot (the parallel schedule: on every robot of the first wafer), as the engine
    schedules them, so they make ``n_init`` (``wafer_size x n_init``) more experiments, which the report
    leaves out (it compares at equal experiments).
``random``
    Uniform random morphologies, uniform random controllers.
``tpe-robot``
    Optuna's TPE: one study over the morphology proposes each wafer (constant liar, ``wafer_size``
    trials asked before any is told; its first wafer is its random start-up), and a fresh TPE study per
    robot over the controller (``n_init`` random start-up trials).
``tpe-joint``
    The same morphology study; the controller level is one TPE study over (controller, morphology) for
    the whole campaign, with the morphology fixed per robot by :class:`optuna.samplers.PartialFixedSampler`
    (``n_init`` random start-up trials, on the first robot).

Every experiment becomes one row: ``wafer`` (1-based), ``robot`` (0-based, fabrication order),
``slot``, ``trial`` (per robot), ``experiment_index``, ``u_m``/``u_c`` (the unit-cube morphology and
controller), ``y`` (observed), ``f`` (noise-free value) and ``phase`` (``init``, ``bo``, ``random``,
``tpe``). Seeds: the engine's streams of :mod:`fabloop.bench.compare_methods`; random search draws
from ``[seed, 2]``; TPE seeds from ``[seed, 3, ...]``; observation noise from ``[seed, 9]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fabloop.bench.suite_functions import TestFunction

HPC_SUITE_METHODS = ("hpc-bbo-contextual", "hpc-bbo", "hpc-bbo-contextual-parallel")
#: All methods, in report order; the default set leaves out the parallel schedule.
SUITE_METHODS: tuple[str, ...] = (
    "hpc-bbo-contextual",
    "hpc-bbo",
    "random",
    "tpe-robot",
    "tpe-joint",
    "hpc-bbo-contextual-parallel",
)
DEFAULT_METHODS: tuple[str, ...] = SUITE_METHODS[:5]


@dataclass(frozen=True)
class Campaign:
    """The campaign budget of one suite run.

    Attributes:
        n_wafers: Wafers (fabrication cycles).
        wafer_size: Robots per wafer.
        trials: Controller experiments per robot.
        n_init: Random start-up controllers (HPC-BBO's ``n_ctrl_init``, TPE's ``n_startup_trials``).
        share_every: Rounds between sibling exchanges of the parallel contextual schedule.
    """

    n_wafers: int
    wafer_size: int
    trials: int
    n_init: int
    share_every: int = 3

    def __post_init__(self) -> None:
        for name in ("n_wafers", "wafer_size", "trials", "n_init", "share_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"Campaign.{name} must be >= 1")
        if self.trials <= self.n_init:
            raise ValueError("Campaign.trials must exceed n_init (non-contextual robots need a BO phase)")

    @property
    def n_experiments(self) -> int:
        """Experiments every method is compared at: wafers x robots x trials."""
        return self.n_wafers * self.wafer_size * self.trials


@dataclass(frozen=True)
class _EngineBudget:
    """The :class:`~fabloop.bench.compare_methods.HpcBudget` of a campaign for one HPC-BBO variant."""

    n_wafers: int
    wafer_size: int
    n_ctrl_iters: int
    n_ctrl_init: int
    share_every: int


def _unit_space(prefix: str, d: int) -> Any:
    from optimizer import Param, Space

    return Space(tuple(Param(f"{prefix}{i}", 0.0, 1.0) for i in range(d)))


def run_suite_method(method: str, fn: TestFunction, seed: int, campaign: Campaign) -> list[dict[str, Any]]:
    """All rows of one (method, function, seed) campaign, in experiment order.

    Raises:
        ValueError: on an unknown method.
    """
    noise = np.random.default_rng([seed, 9])
    rows: list[dict[str, Any]] = []

    def add(wafer: int, robot: int, slot: int, trial: int, m: Any, c: Any, y: float, phase: str) -> None:
        m, c = np.asarray(m, dtype=float), np.asarray(c, dtype=float)
        rows.append(
            {
                "wafer": wafer,
                "robot": robot,
                "slot": slot,
                "trial": trial,
                "experiment_index": len(rows),
                "u_m": [float(v) for v in m],
                "u_c": [float(v) for v in c],
                "y": float(y),
                "f": float(fn.value(m, c)),
                "phase": phase,
            }
        )

    def observe(m: Any, c: Any) -> float:
        return fn.observe(np.asarray(m, dtype=float), np.asarray(c, dtype=float), noise)

    if method in HPC_SUITE_METHODS:
        _run_hpc(method, fn, seed, campaign, observe, add)
    elif method == "random":
        _run_random(fn, seed, campaign, observe, add)
    elif method in ("tpe-robot", "tpe-joint"):
        from fabloop.bench.suite_tpe import run_tpe

        run_tpe(method, fn, seed, campaign, observe, add)
    else:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(SUITE_METHODS)}")
    return rows


def _run_hpc(
    method: str,
    fn: TestFunction,
    seed: int,
    campaign: Campaign,
    observe: Callable[[Any, Any], float],
    add: Callable[..., None],
) -> None:
    from fabloop.bench.compare_methods import run_hpc_campaign

    contextual = method != "hpc-bbo"
    budget = _EngineBudget(
        n_wafers=campaign.n_wafers,
        wafer_size=campaign.wafer_size,
        n_ctrl_iters=campaign.trials if contextual else campaign.trials - campaign.n_init,
        n_ctrl_init=campaign.n_init,
        share_every=campaign.share_every,
    )

    def evaluate(theta_m: Any, theta_c: Any) -> dict[str, Any]:
        y = observe(theta_m, theta_c)
        return {
            "reward": y,
            "dx": 0.0,
            "dy": 0.0,
            "saturation_fraction": 0.0,
            "fell_over": False,
            "wall_s": 0.0,
        }

    def record(row: dict[str, Any]) -> None:
        add(
            row["cycle"],
            row["morphology_index"],
            row["slot"],
            row["trial"],
            row["theta_m"],
            row["theta_c"],
            row["reward"],
            row["phase"],
        )

    run_hpc_campaign(
        method,
        seed,
        budget,
        evaluate,
        record,
        controller_space=_unit_space("c", fn.d_c),
        morphology_space=_unit_space("m", fn.d_m),
    )


def _run_random(
    fn: TestFunction,
    seed: int,
    campaign: Campaign,
    observe: Callable[[Any, Any], float],
    add: Callable[..., None],
) -> None:
    rng = np.random.default_rng([seed, 2])
    robot = 0
    for w in range(campaign.n_wafers):
        wafer = rng.random((campaign.wafer_size, fn.d_m))
        for slot, m in enumerate(wafer):
            for t in range(campaign.trials):
                c = rng.random(fn.d_c)
                add(w + 1, robot, slot, t, m, c, observe(m, c), "random")
            robot += 1
