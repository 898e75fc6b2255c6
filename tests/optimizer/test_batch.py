"""propose_batch: K distinct in-bounds points, shrinking std, pending points, paper_compat, errors."""

import numpy as np
import pytest

from optimizer import GaussianProcess, UcbSettings, propose_batch
from optimizer.batch import DUPLICATE_TOL

BOUNDS = np.array([[0.7, 1.4], [0.7, 1.4], [0.7, 1.4]])


def _data(n=12, seed=0):
    rng = np.random.default_rng(seed)
    X = BOUNDS[:, 0] + rng.random((n, 3)) * 0.7
    y = -((X - 1.1) ** 2).sum(1) + 0.01 * rng.standard_normal(n)
    return X, y


def _unit(X):
    return (X - BOUNDS[:, 0]) / 0.7


def _max_norm_gaps(P):
    return [np.max(np.abs(a - b)) for i, a in enumerate(P) for b in P[i + 1 :]]


def test_wafer_is_distinct_in_bounds_and_shrinks_std_at_its_points():
    X, y = _data()
    W = propose_batch(X, y, BOUNDS, 5, np.random.default_rng(1))
    assert W.shape == (5, 3)
    assert np.all((W >= BOUNDS[:, 0]) & (W <= BOUNDS[:, 1]))
    assert min(_max_norm_gaps(W / 0.7)) > DUPLICATE_TOL
    # hallucinating the wafer at the posterior mean shrinks the std there and leaves the mean alone
    gp = GaussianProcess().fit(_unit(X), y, rng=np.random.default_rng(2))
    mean0, std0 = gp.predict(_unit(W))
    fant = gp.condition_on(_unit(W), mean0)
    mean1, std1 = fant.predict(_unit(W))
    assert np.allclose(mean0, mean1, atol=1e-8) and np.all(std1 < std0)


def test_picks_spread_out_instead_of_repeating_the_argmax():
    X, y = _data()
    W = propose_batch(X, y, BOUNDS, 5, np.random.default_rng(3))
    assert min(_max_norm_gaps(_unit(W))) > 0.05  # the std shrinks around each pick


def test_pending_points_are_hallucinated_and_never_proposed():
    X, y = _data()
    free = propose_batch(X, y, BOUNDS, 1, np.random.default_rng(4))
    with_pending = propose_batch(X, y, BOUNDS, 1, np.random.default_rng(4), pending=free)
    assert np.max(np.abs(_unit(with_pending) - _unit(free))) > 0.05


def test_pure_exploitation_still_returns_distinct_points():
    X, y = _data()
    greedy = UcbSettings(beta_schedule="constant", sqrt_beta=0.0)
    W = propose_batch(X, y, BOUNDS, 4, np.random.default_rng(5), ucb=greedy, pending=X[:2])
    pts = np.vstack([_unit(X[:2]), _unit(W)])
    assert min(_max_norm_gaps(pts)) > DUPLICATE_TOL


def test_paper_compat_refits_on_hallucinations_and_stays_valid():
    X, y = _data()
    W = propose_batch(X, y, BOUNDS, 3, np.random.default_rng(6), ucb=UcbSettings(paper_compat=True))
    assert W.shape == (3, 3) and np.all((W >= BOUNDS[:, 0]) & (W <= BOUNDS[:, 1]))
    assert min(_max_norm_gaps(_unit(W))) > DUPLICATE_TOL


def test_same_seed_same_batch_and_gp_warm_start_is_not_modified():
    X, y = _data()
    a = propose_batch(X, y, BOUNDS, 3, np.random.default_rng(7))
    b = propose_batch(X, y, BOUNDS, 3, np.random.default_rng(7))
    assert np.array_equal(a, b)
    warm = GaussianProcess()
    propose_batch(X, y, BOUNDS, 2, np.random.default_rng(7), gp=warm)
    assert not warm.is_fitted


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda X, y, b: (X, np.where(np.arange(len(y)) == 2, np.nan, y), b), r"y\[2\] is nan"),
        (lambda X, y, b: (X + 1.0, y, b), "outside its bounds"),
        (lambda X, y, b: (X[:, :2], y, b), r"shape \(n, 3\)"),
        (lambda X, y, b: (X, y[:-1], b), "y must have shape"),
        (lambda X, y, b: (X, y, b[::-1, ::-1]), "low < high"),
        (lambda X, y, b: (X[:0], y[:0], b), "at least one observation"),
    ],
)
def test_bad_inputs_raise(mutate, match):
    X, y = _data()
    X, y, b = mutate(X, y, BOUNDS)
    with pytest.raises(ValueError, match=match):
        propose_batch(X, y, b, 2, np.random.default_rng(0))


def test_bad_q_and_pending_raise():
    X, y = _data()
    with pytest.raises(ValueError, match="q must be"):
        propose_batch(X, y, BOUNDS, 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="pending"):
        propose_batch(X, y, BOUNDS, 1, np.random.default_rng(0), pending=np.full((1, 3), np.nan))
