"""propose_wafer: first wafer from an initial design, later wafers from GP-BUCB, validated inputs."""

import numpy as np
import pytest

from optimizer import PAPER_MORPHOLOGY_SPACE as M
from optimizer import propose_wafer


def _done(n=8, seed=0):
    rng = np.random.default_rng(seed)
    X = M.from_unit(rng.random((n, 3)))
    return X, -((M.to_unit(X) - 0.4) ** 2).sum(1)


@pytest.mark.parametrize("design", ["sobol", "random"])
def test_first_wafer_is_an_initial_design(design):
    a = propose_wafer(
        space=M, X_done=None, y_done=None, K=5, rng=np.random.default_rng(1), init_design=design
    )
    b = propose_wafer(
        space=M, X_done=np.zeros((0, 3)), y_done=[], K=5, rng=np.random.default_rng(1), init_design=design
    )
    assert a.shape == (5, 3) and np.array_equal(a, b)
    M.validate(a)


def test_later_wafer_is_valid_distinct_and_reproducible():
    X, y = _done()
    kw = {"space": M, "X_done": X, "y_done": y, "K": 5, "X_pending": X[:1]}
    a = propose_wafer(rng=np.random.default_rng(2), **kw)
    b = propose_wafer(rng=np.random.default_rng(2), **kw)
    assert a.shape == (5, 3) and np.array_equal(a, b)
    M.validate(a)
    assert len({tuple(np.round(r, 9)) for r in a}) == 5


def test_a_single_good_robot_is_enough():
    X, y = _done(n=1)
    W = propose_wafer(space=M, X_done=X, y_done=y, K=5, rng=np.random.default_rng(3))
    assert W.shape == (5, 3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"y_done": "nan"}, "finite"),
        ({"y_done": "inf"}, "finite"),
        ({"X_done": "oob"}, "leg_scale_front.*outside its bounds"),
        ({"y_done": "short"}, "one reward per morphology"),
        ({"K": 0}, "K"),
        ({"K": 2.5}, "K"),
        ({"init_design": "grid"}, "init_design"),
        ({"X_pending": np.array([[0.1, 1.0, 1.0]])}, "outside its bounds"),
        ({"X_done": "wide"}, r"shape \(3,\) or \(n, 3\)"),
    ],
)
def test_bad_inputs_raise(kwargs, match):
    X, y = _done()
    args = {"space": M, "X_done": X, "y_done": y, "K": 5, "rng": np.random.default_rng(0)}
    if kwargs.get("y_done") == "nan":
        y = y.copy()
        y[4] = np.nan
        kwargs = {"y_done": y}
    elif kwargs.get("y_done") == "inf":
        y = y.copy()
        y[0] = -np.inf
        kwargs = {"y_done": y}
    elif kwargs.get("y_done") == "short":
        kwargs = {"y_done": y[:-2]}
    elif kwargs.get("X_done") == "oob":
        X = X.copy()
        X[2, 0] = 1.5
        kwargs = {"X_done": X}
    elif kwargs.get("X_done") == "wide":
        kwargs = {"X_done": np.hstack([X, X[:, :1]])}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        propose_wafer(**args)


def test_rewards_without_morphologies_raise():
    with pytest.raises(ValueError, match="X_done is empty"):
        propose_wafer(space=M, X_done=None, y_done=[1.0], K=5, rng=np.random.default_rng(0))
