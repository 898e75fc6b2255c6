"""Standard BO beats random search on Branin (2-d) and Hartmann-6 (median simple regret, 10 seeds)."""

import numpy as np
import pytest

from optimizer import GpFitSettings, Param, RandomSearch, Space, StandardBo

BRANIN = Space((Param("x1", -5.0, 10.0), Param("x2", 0.0, 15.0)))
BRANIN_MIN = 0.397887
H6 = Space(tuple(Param(f"x{i}", 0.0, 1.0) for i in range(6)))
H6_MIN = -3.32237
_A = np.array(
    [
        [10, 3, 17, 3.5, 1.7, 8],
        [0.05, 10, 17, 0.1, 8, 14],
        [3, 3.5, 1.7, 10, 17, 8],
        [17, 8, 0.05, 10, 0.1, 14],
    ]
)
_P = 1e-4 * np.array(
    [
        [1312, 1696, 5569, 124, 8283, 5886],
        [2329, 4135, 8307, 3736, 1004, 9991],
        [2348, 1451, 3522, 2883, 3047, 6650],
        [4047, 8828, 8732, 5743, 1091, 381],
    ]
)
_ALPHA = np.array([1.0, 1.2, 3.0, 3.2])


def branin(x):
    x1, x2 = x
    return (
        (x2 - 5.1 / (4 * np.pi**2) * x1**2 + 5 / np.pi * x1 - 6) ** 2
        + 10 * (1 - 1 / (8 * np.pi)) * np.cos(x1)
        + 10
    )


def hartmann6(x):
    return -float(np.sum(_ALPHA * np.exp(-np.sum(_A * (x - _P) ** 2, axis=1))))


def _simple_regret(opt, f, f_min, budget):
    best = -np.inf
    for _ in range(budget):
        x = opt.ask()
        y = -f(x)  # the optimizers maximise
        opt.tell(x, y)
        best = max(best, y)
    return -best - f_min


def test_known_minima():
    assert branin(np.array([np.pi, 2.275])) == pytest.approx(BRANIN_MIN, abs=1e-5)
    assert hartmann6(np.array([0.20169, 0.150011, 0.476874, 0.275332, 0.311652, 0.6573])) == pytest.approx(
        H6_MIN, abs=1e-4
    )


@pytest.mark.parametrize(
    ("space", "f", "f_min", "budget"), [(BRANIN, branin, BRANIN_MIN, 25), (H6, hartmann6, H6_MIN, 30)]
)
def test_standard_bo_beats_random_search(space, f, f_min, budget):
    fast_fit = GpFitSettings(n_restarts=0)  # warm-started every step; keeps the test a few seconds
    bo = [
        _simple_regret(
            StandardBo(space, np.random.default_rng(s), n_candidates=256, gp_settings=fast_fit),
            f,
            f_min,
            budget,
        )
        for s in range(10)
    ]
    rs = [_simple_regret(RandomSearch(space, np.random.default_rng(s)), f, f_min, budget) for s in range(10)]
    assert np.median(bo) < 0.5 * np.median(rs), (np.median(bo), np.median(rs))
    assert sum(b < r for b, r in zip(bo, rs)) >= 8
