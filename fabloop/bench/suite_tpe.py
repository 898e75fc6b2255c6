"""The off-the-shelf TPE peer of the benchmark suite (Optuna; a benchmark-only dependency).

Two controller levels share one morphology level (see :mod:`fabloop.bench.suite_methods`):
``tpe-robot`` (a fresh TPE study per robot) and ``tpe-joint`` (one TPE study over controller and
morphology for the campaign, the morphology fixed per robot). The morphology study proposes a wafer
as ``wafer_size`` trials asked together with the constant liar, then told the robots' scores.
Samplers use Optuna's defaults apart from the seed, ``n_startup_trials`` and ``constant_liar``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from fabloop.bench.suite_functions import TestFunction


def require_optuna() -> Any:
    """Import Optuna (quiet), or raise a clear error naming the extra that installs it.

    Raises:
        RuntimeError: when Optuna is not installed.
    """
    try:
        import optuna
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError(
            "the TPE methods of `fabloop bench suite` need Optuna: pip install -e '.[bench]' "
            "(or leave tpe-robot/tpe-joint out of --methods)"
        ) from exc
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _seed(*key: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in key]).generate_state(1)[0])


def run_tpe(
    method: str,
    fn: TestFunction,
    seed: int,
    campaign: Any,
    observe: Callable[[Any, Any], float],
    add: Callable[..., None],
) -> None:
    """Run one TPE campaign (``tpe-robot`` or ``tpe-joint``), reporting each experiment to ``add``."""
    import warnings

    optuna = require_optuna()
    from optuna.distributions import FloatDistribution

    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    m_names = [f"m{i}" for i in range(fn.d_m)]
    c_names = [f"c{i}" for i in range(fn.d_c)]
    m_dists = {n: FloatDistribution(0.0, 1.0) for n in m_names}
    c_dists = {n: FloatDistribution(0.0, 1.0) for n in c_names}
    morph = optuna.create_study(
        direction="maximize",
        sampler=optuna.samplers.TPESampler(
            seed=_seed(seed, 3, 0), n_startup_trials=campaign.wafer_size, constant_liar=True
        ),
    )
    joint = None
    joint_base = None
    if method == "tpe-joint":
        joint_base = optuna.samplers.TPESampler(seed=_seed(seed, 3, 1), n_startup_trials=campaign.n_init)
        joint = optuna.create_study(direction="maximize", sampler=joint_base)
    robot = 0
    for w in range(campaign.n_wafers):
        asked = [morph.ask(m_dists) for _ in range(campaign.wafer_size)]
        for slot, mt in enumerate(asked):
            m = np.array([mt.params[n] for n in m_names])
            if joint is not None:
                fixed = {n: float(v) for n, v in zip(m_names, m)}
                joint.sampler = optuna.samplers.PartialFixedSampler(fixed, joint_base)
                study, dists = joint, {**c_dists, **m_dists}
            else:
                sampler = optuna.samplers.TPESampler(
                    seed=_seed(seed, 3, 2, robot), n_startup_trials=campaign.n_init
                )
                study, dists = optuna.create_study(direction="maximize", sampler=sampler), c_dists
            best = -np.inf
            for t in range(campaign.trials):
                phase = "init" if len(study.trials) < campaign.n_init else "tpe"
                trial = study.ask(dists)
                c = np.array([trial.params[n] for n in c_names])
                y = observe(m, c)
                study.tell(trial, y)
                add(w + 1, robot, slot, t, m, c, y, phase)
                best = max(best, y)
            morph.tell(mt, float(best))
            robot += 1
