"""The controller landscape: random controllers on a few morphologies, and what transplanting costs.

HPC-BBO relies on two properties of the reward (docs/algorithm.md §8, Table I of the paper):

1. the controller space is searchable: rewards spread (not all near zero, not all saturated), and the
   good controllers clearly beat the median;
2. the best controller depends on the morphology: moving the best controller of one morphology to
   another loses reward.

:func:`sample_landscape` evaluates the same uniform random controllers on every morphology, so the
transplant table (each morphology's best controller on every other morphology) needs no extra episodes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.config import SimConfig
from sim.cpg import CONTROLLER_PARAMS, FloatArray
from sim.morphology import Morphology
from sim.rollout import SimEvaluator

#: Three contrasting morphologies: nominal, long front legs, long rear legs.
DEFAULT_MORPHOLOGIES: tuple[tuple[float, float, float], ...] = (
    (1.0, 1.0, 1.0),
    (1.4, 0.85, 0.7),
    (0.7, 1.2, 1.4),
)
#: |reward| below this is "did not move", m.
NEAR_ZERO_M = 0.05
#: A controller is "saturated" when at least this fraction of its motor targets hit the stroke limits.
SATURATED_FRACTION = 0.99
#: Size of the perturbation of the sensitivity check, relative to each parameter's range.
PERTURBATION_REL = 1e-6


def uniform_controllers(n: int, rng: np.random.Generator) -> FloatArray:
    """``(n, 8)`` controllers drawn uniformly inside the ``CONTROLLER_PARAMS`` box."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    lo = np.array([p.low for p in CONTROLLER_PARAMS])
    hi = np.array([p.high for p in CONTROLLER_PARAMS])
    return lo + rng.random((n, len(CONTROLLER_PARAMS))) * (hi - lo)


def _ranks(x: FloatArray) -> FloatArray:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x), dtype=np.float64)
    return ranks


def spearman(a: FloatArray, b: FloatArray) -> float:
    """Spearman rank correlation of two ``(n,)`` vectors (ties broken by position)."""
    ra, rb = _ranks(np.asarray(a)), _ranks(np.asarray(b))
    if np.std(ra) == 0.0 or np.std(rb) == 0.0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


@dataclass(frozen=True)
class Landscape:
    """Rewards of ``n_c`` controllers on ``n_m`` morphologies.

    Attributes:
        morphologies: ``(n_m, 3)`` leg scales.
        controllers: ``(n_c, 8)`` controllers.
        rewards: ``(n_m, n_c)`` episode rewards, m.
        saturation: ``(n_m, n_c)`` saturation fractions.
        fell_over: ``(n_m, n_c)`` fell-over flags.
        wall_s: ``(n_m, n_c)`` episode wall times, s.
        config_hash: Hash of the simulation settings.
        top_sensitivity_m: ``(n_m, k)`` reward change of each morphology's ``k`` best controllers when
            every parameter moves by ``PERTURBATION_REL`` of its range (a random direction), m: the
            "noise" an optimiser sees near the top (``k = 0``: not measured).
    """

    morphologies: FloatArray
    controllers: FloatArray
    rewards: FloatArray
    saturation: FloatArray
    fell_over: np.ndarray
    wall_s: FloatArray
    config_hash: str
    top_sensitivity_m: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))

    def best_indices(self) -> list[int]:
        """Index of the best controller of each morphology, ``(n_m,)``."""
        return [int(i) for i in np.argmax(self.rewards, axis=1)]

    def transplant(self) -> FloatArray:
        """``(n_m, n_m)`` rewards ``T[i, j]`` of morphology ``i``'s best controller on morphology ``j``, m."""
        best = self.best_indices()
        return np.array([[self.rewards[j, best[i]] for j in range(len(best))] for i in range(len(best))])

    def transplant_loss_pct(self) -> FloatArray:
        """Table I layout: ``100 (R(m_j, c_i) - R(m_j, c_j)) / |R(m_j, c_j)|``, rows = controllers."""
        t = self.transplant()
        own = np.diag(t)
        with np.errstate(divide="ignore", invalid="ignore"):
            return 100.0 * (t - own[None, :]) / np.abs(own)[None, :]

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures: per-morphology spread, best controllers, transplant table, rank agreement."""
        per = []
        for k, m in enumerate(self.morphologies):
            r = self.rewards[k]
            pct = np.percentile(r, [10, 25, 50, 75, 90])
            per.append(
                {
                    "morphology": [float(v) for v in m],
                    "reward_p10": float(pct[0]),
                    "reward_p25": float(pct[1]),
                    "reward_p50": float(pct[2]),
                    "reward_p75": float(pct[3]),
                    "reward_p90": float(pct[4]),
                    "reward_min": float(r.min()),
                    "reward_max": float(r.max()),
                    "frac_positive": float(np.mean(r > 0.0)),
                    "frac_near_zero": float(np.mean(np.abs(r) < NEAR_ZERO_M)),
                    "frac_saturated": float(np.mean(self.saturation[k] >= SATURATED_FRACTION)),
                    "saturation_mean": float(self.saturation[k].mean()),
                    "frac_fell_over": float(np.mean(self.fell_over[k])),
                    "best_index": int(np.argmax(r)),
                    "best_over_median_m": float(r.max() - pct[2]),
                }
            )
            if self.top_sensitivity_m.size:
                sens = self.top_sensitivity_m[k]
                per[-1]["top_sensitivity_m_median"] = float(np.median(sens))
                per[-1]["top_sensitivity_m_max"] = float(sens.max())
        n_m = len(self.morphologies)
        best = self.best_indices()
        rank_corr = [[spearman(self.rewards[i], self.rewards[j]) for j in range(n_m)] for i in range(n_m)]
        loss = self.transplant_loss_pct()
        off_diag = [loss[i, j] for i in range(n_m) for j in range(n_m) if i != j]
        return {
            "n_controllers": int(self.controllers.shape[0]),
            "n_morphologies": n_m,
            "config_hash": self.config_hash,
            "episode_wall_s_p50": float(np.median(self.wall_s)),
            "morphologies": per,
            "best_controllers": [[float(v) for v in self.controllers[i]] for i in best],
            "best_controllers_distinct": len(set(best)),
            "transplant_reward_m": self.transplant().tolist(),
            "transplant_loss_pct": loss.tolist(),
            "transplant_loss_pct_mean": float(np.mean(off_diag)) if off_diag else 0.0,
            "transplant_loss_pct_worst": float(np.min(off_diag)) if off_diag else 0.0,
            "reward_rank_corr": rank_corr,
        }


def sample_landscape(
    n_controllers: int = 200,
    morphologies: Sequence[Sequence[float]] = DEFAULT_MORPHOLOGIES,
    *,
    seed: int = 0,
    config: SimConfig | None = None,
    n_sensitivity: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Landscape:
    """Evaluate ``n_controllers`` uniform random controllers on each morphology.

    Args:
        n_controllers: Controllers drawn (the same ones on every morphology).
        morphologies: ``(n_m, 3)`` leg scales.
        seed: Seed of the controller draw.
        config: Simulation settings (``SimConfig()`` if None).
        n_sensitivity: Re-evaluate each morphology's this many best controllers once, perturbed by
            ``PERTURBATION_REL`` of every range (``n_m * n_sensitivity`` extra episodes).
        progress: Called as ``progress(done, total)`` after each episode.

    Returns:
        The :class:`Landscape` (``n_m * (n_controllers + n_sensitivity)`` episodes).

    Raises:
        ValueError: A morphology out of bounds, or ``n_controllers < 1``.
    """
    morphs = [Morphology.from_sequence(m) for m in morphologies]
    if not morphs:
        raise ValueError("at least one morphology is needed")
    if not 0 <= n_sensitivity <= n_controllers:
        raise ValueError(f"n_sensitivity must be in [0, n_controllers], got {n_sensitivity}")
    rng = np.random.default_rng(seed)
    controllers = uniform_controllers(n_controllers, rng)
    shape = (len(morphs), n_controllers)
    rewards, saturation, wall = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    fell = np.zeros(shape, dtype=bool)
    sensitivity = np.zeros((len(morphs), n_sensitivity))
    total, done = shape[0] * (shape[1] + n_sensitivity), 0
    with SimEvaluator(config) as evaluator:
        for k, morph in enumerate(morphs):
            for i, ctrl in enumerate(controllers):
                t0 = time.perf_counter()
                res = evaluator.evaluate(morph, ctrl)
                rewards[k, i], saturation[k, i], fell[k, i] = (
                    res.reward,
                    res.saturation_fraction,
                    res.fell_over,
                )
                wall[k, i] = time.perf_counter() - t0
                done += 1
                if progress is not None:
                    progress(done, total)
        lo = np.array([p.low for p in CONTROLLER_PARAMS])
        hi = np.array([p.high for p in CONTROLLER_PARAMS])
        for k, morph in enumerate(morphs):
            top = np.argsort(-rewards[k], kind="stable")[:n_sensitivity]
            for j, i in enumerate(top):
                step = PERTURBATION_REL * (hi - lo) * rng.choice([-1.0, 1.0], size=len(lo))
                nudged = np.clip(controllers[i] + step, lo, hi)
                sensitivity[k, j] = abs(evaluator.evaluate(morph, nudged).reward - rewards[k, i])
                done += 1
                if progress is not None:
                    progress(done, total)
        config_hash = evaluator.config_hash
    return Landscape(
        morphologies=np.array([m.as_tuple() for m in morphs]),
        controllers=controllers,
        rewards=rewards,
        saturation=saturation,
        fell_over=fell,
        wall_s=wall,
        config_hash=config_hash,
        top_sensitivity_m=sensitivity,
    )
