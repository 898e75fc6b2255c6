"""The bounded training set: caps, own trials, nearest morphologies, best trials, random fill."""

import numpy as np

from optimizer import select_training_set


def _select(n_own=10, m=500, cap=100, fit=40, near=0.5, best=0.1, seed=0):
    rng = np.random.default_rng(seed)
    ctx = rng.random((m, 3))
    y = rng.standard_normal(m)
    sel = select_training_set(
        own_y=rng.standard_normal(n_own),
        shared_context=ctx,
        shared_y=y,
        context=np.array([0.5, 0.5, 0.5]),
        max_points=cap,
        fit_max_points=fit,
        nearest_fraction=near,
        best_fraction=best,
        rng=np.random.default_rng(seed + 1),
    )
    return sel, ctx, y


def test_everything_fits_under_the_cap():
    sel, _, _ = _select(m=50, cap=100, fit=100)
    assert sel.own.tolist() == list(range(10)) and sel.shared.tolist() == list(range(50))
    assert sel.fit_subset.tolist() == list(range(60))


def test_cap_keeps_own_nearest_and_best_and_fills_randomly():
    sel, ctx, y = _select()
    assert sel.size == 100 and sel.own.size == 10 and sel.shared.size == 90
    dist = np.linalg.norm(ctx - 0.5, axis=1)
    nearest = set(np.argsort(dist, kind="stable")[:50].tolist())
    assert nearest <= set(sel.shared.tolist())
    rest = np.setdiff1d(np.arange(500), list(nearest))
    best = set(rest[np.argsort(-y[rest], kind="stable")[:10]].tolist())
    assert best <= set(sel.shared.tolist())
    assert len(np.unique(sel.shared)) == 90


def test_fit_subset_takes_own_trials_first_then_a_random_share():
    sel, _, _ = _select(fit=40)
    assert sel.fit_subset.size == 40 and len(np.unique(sel.fit_subset)) == 40
    assert set(range(10)) <= set(sel.fit_subset.tolist())
    assert sel.fit_subset.max() < sel.size


def test_more_own_trials_than_the_cap_keeps_the_best_half_and_the_latest():
    rng = np.random.default_rng(0)
    own_y = rng.standard_normal(30)
    sel = select_training_set(
        own_y=own_y,
        shared_context=np.zeros((0, 3)),
        shared_y=np.zeros(0),
        context=np.zeros(3),
        max_points=10,
        fit_max_points=10,
        nearest_fraction=0.5,
        best_fraction=0.1,
        rng=rng,
    )
    assert sel.own.size == 10 and sel.shared.size == 0
    assert set(np.argsort(-own_y)[:5].tolist()) <= set(sel.own.tolist())
    assert 29 in sel.own


def test_same_rng_same_selection():
    a, _, _ = _select(seed=3)
    b, _, _ = _select(seed=3)
    assert np.array_equal(a.shared, b.shared) and np.array_equal(a.fit_subset, b.fit_subset)
