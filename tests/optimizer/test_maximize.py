"""maximize_acquisition: finds optima, honours fixed dims and seeds, both gradient paths."""

import numpy as np
import pytest

from optimizer import maximize_acquisition
from optimizer.maximize import ranked_maxima

TARGET = np.array([0.23, 0.71, 0.52])


def _quadratic(P):
    return -((P - TARGET) ** 2).sum(1)


def _quadratic_grad(P):
    return _quadratic(P), -2.0 * (P - TARGET)


@pytest.mark.parametrize("f_grad", [None, _quadratic_grad])
def test_finds_an_interior_optimum(f_grad):
    x = maximize_acquisition(_quadratic, 3, np.random.default_rng(0), n_candidates=64, f_grad=f_grad)
    assert np.allclose(x, TARGET, atol=1e-4)


def test_fixed_dimensions_are_held():
    x = maximize_acquisition(_quadratic, 3, np.random.default_rng(0), fixed={1: 0.1}, n_candidates=64)
    assert x[1] == 0.1
    assert np.allclose(x[[0, 2]], TARGET[[0, 2]], atol=1e-4)
    all_fixed = maximize_acquisition(_quadratic, 3, np.random.default_rng(0), fixed={0: 0.2, 1: 0.3, 2: 0.4})
    assert all_fixed.tolist() == [0.2, 0.3, 0.4]


def test_optimum_on_the_boundary_stays_in_the_cube():
    x = maximize_acquisition(lambda P: P.sum(1), 4, np.random.default_rng(1), n_candidates=32)
    assert np.all((x >= 0) & (x <= 1)) and np.allclose(x, 1.0)


def test_seed_points_find_a_needle_the_candidates_miss():
    peak = np.array([0.9137, 0.0531])

    def needle(P):
        return np.exp(-((P - peak) ** 2).sum(1) / 1e-6)

    rng = np.random.default_rng(2)
    without = maximize_acquisition(needle, 2, rng, n_candidates=16, n_polish=0)
    assert needle(without[None, :])[0] < 1e-3
    x = maximize_acquisition(needle, 2, np.random.default_rng(2), n_candidates=16, x_seeds=[peak + 2e-4])
    assert np.allclose(x, peak, atol=1e-4)


def test_ranked_maxima_are_sorted_best_first():
    points, values = ranked_maxima(_quadratic, 3, np.random.default_rng(3), n_candidates=50, n_polish=5)
    assert points.shape == (50, 3) and np.all(np.diff(values[:5]) <= 0) and np.all(np.diff(values[5:]) <= 0)
    assert values[0] == pytest.approx(0.0, abs=1e-8)


def test_non_finite_values_count_as_worst():
    def f(P):
        v = _quadratic(P)
        v[P[:, 0] < 0.5] = np.nan
        return v

    x = maximize_acquisition(f, 3, np.random.default_rng(4), n_candidates=128)
    assert x[0] >= 0.5


def test_same_seed_same_answer():
    def f(P):
        return np.sin(7 * P).sum(1)

    a = maximize_acquisition(f, 3, np.random.default_rng(5))
    b = maximize_acquisition(f, 3, np.random.default_rng(5))
    assert np.array_equal(a, b)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fixed": {3: 0.5}}, "fixed dimension"),
        ({"fixed": {0: 1.5}}, "must be in"),
        ({"fixed": [0.5]}, "mapping"),
        ({"x_seeds": np.ones((2, 2))}, "x_seeds"),
        ({"n_candidates": 0}, "n_candidates"),
        ({"n_polish": -1}, "n_polish"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        maximize_acquisition(_quadratic, 3, np.random.default_rng(0), **kwargs)


def test_wrong_output_shape_and_bad_d_raise():
    with pytest.raises(ValueError, match="acquisition returned shape"):
        maximize_acquisition(lambda P: P, 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="d must be"):
        maximize_acquisition(_quadratic, 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="Generator"):
        maximize_acquisition(_quadratic, 3, 0)
