"""The controller search on objectives it was not tuned for: no corners on a flat landscape, no
near-copies, a trust region that follows the robot's trials (docs/robust-search.md)."""

import numpy as np
import pytest

from optimizer import ControllerSearch, ControllerSearchSettings, Param, Space
from optimizer.maximize import ranked_maxima
from optimizer.trust_region import TrustRegion

CTRL6 = Space(tuple(Param(f"c{i}", 0.0, 1.0) for i in range(6)))
MORPH3 = Space(tuple(Param(f"m{i}", 0.0, 1.0) for i in range(3)))
FAST = ControllerSearchSettings(n_candidates=512, n_restarts_start=1, n_restarts_refit=0)


def _search(settings=FAST, seed=0, contextual=True, morphology=(0.3, 0.6, 0.5)):
    return ControllerSearch(
        controller_space=CTRL6,
        morphology_space=MORPH3,
        morphology=np.array(morphology),
        contextual=contextual,
        n_init=5,
        rng=np.random.default_rng(seed),
        settings=settings,
    )


def _flat_run(settings, n=25, seed=0):
    """Proposals of one robot on pure noise (a flat landscape): ``(n, 6)`` unit-cube controllers."""
    search = _search(settings, seed=seed)
    noise = np.random.default_rng([seed, 1])
    out = []
    for _ in range(n):
        x = search.ask()
        out.append(x)
        search.tell(x, float(0.01 * noise.standard_normal()))
    return np.array(out), search


def _bound_share(U):
    return float(np.mean((U < 1e-6) | (U > 1 - 1e-6)))


def test_on_a_flat_landscape_the_search_fills_the_box_instead_of_seeking_its_corners():
    U, search = _flat_run(FAST)
    assert not search.model_sees_signal()
    assert _bound_share(U) <= 0.10
    # the proposals after the random start cover the box: every coordinate spreads over [0, 1]
    later = U[5:]
    assert np.all(later.min(axis=0) < 0.25) and np.all(later.max(axis=0) > 0.75)


def test_without_the_fallback_and_trust_region_a_flat_landscape_pulls_to_the_corners():
    """The failure the robust defaults exist for: plain GP-UCB over the whole box on pure noise."""
    plain = ControllerSearchSettings(
        acquisition="ucb",
        n_candidates=512,
        n_restarts_start=1,
        n_restarts_refit=0,
        trust_region=False,
        duplicate_radius=0.0,
        no_signal_fallback=False,
        noise_variance_max=0.5,
    )
    U, _ = _flat_run(plain)
    assert _bound_share(U[5:]) > 0.25


def test_no_near_duplicate_proposals_on_a_flat_landscape():
    U, _ = _flat_run(FAST)
    for i in range(1, len(U)):
        assert np.sqrt(((U[:i] - U[i]) ** 2).sum(axis=1)).min() >= FAST.duplicate_radius


def test_a_lone_outlier_counts_as_signal_and_the_search_stays_near_it():
    search = _search(seed=3)
    rng = np.random.default_rng(4)
    for _ in range(12):
        x = rng.random(6)
        search.tell(x, float(0.01 * rng.standard_normal()))
    peak = np.full(6, 0.4)
    search.tell(peak, 1.0)
    x = search.ask()
    assert search.model_sees_signal()
    lo, hi = search._trust_box(search.model, None)
    assert np.all(x >= lo[:6] - 1e-12) and np.all(x <= hi[:6] + 1e-12)
    assert np.abs(x - peak).max() <= 0.5 * search.trust_region.length * 4


def test_thompson_draws_have_the_posterior_mean_and_variance():
    from optimizer.gp import GaussianProcess

    rng = np.random.default_rng(7)
    X = rng.random((20, 3))
    gp = GaussianProcess().fit(X, np.sin(3 * X).sum(axis=1), rng=rng)
    P = rng.random((40, 3))
    draws = gp.sample_posterior(P, np.random.default_rng(8), n_samples=4000)
    mean, std = gp.predict(P)
    assert draws.shape == (4000, 40)
    np.testing.assert_allclose(draws.mean(axis=0), mean, atol=4 * std.max() / np.sqrt(4000) + 1e-9)
    np.testing.assert_allclose(draws.std(axis=0), std, rtol=0.08, atol=1e-6)
    # a draw is joint: two nearly identical points get nearly identical values
    twin = np.vstack([P[0], P[0] + 1e-6])
    d = gp.sample_posterior(twin, np.random.default_rng(9), n_samples=100)
    assert np.abs(d[:, 0] - d[:, 1]).max() < 1e-3 * (std[0] + 1e-3)


def test_thompson_and_ucb_are_both_available_and_stay_in_the_box():
    for acquisition in ("thompson", "ucb"):
        settings = ControllerSearchSettings(n_candidates=256, n_restarts_start=1, acquisition=acquisition)
        search = _search(settings, seed=11)
        rng = np.random.default_rng(12)
        X = rng.random((10, 6))
        search.tell(X, np.exp(-((X - 0.3) ** 2).sum(axis=1) / 0.2))
        x = search.ask()
        assert search.model_sees_signal()
        lo, hi = search._trust_box(search.model, None)
        assert np.all(x >= lo[:6] - 1e-12) and np.all(x <= hi[:6] + 1e-12)
    with pytest.raises(ValueError, match="acquisition must be"):
        ControllerSearchSettings(acquisition="ei")


def test_near_duplicate_rule_keeps_a_copy_only_when_the_model_expects_a_gain():
    search = _search(seed=5)
    rng = np.random.default_rng(6)
    X = rng.random((15, 6))
    y = np.exp(-((X - 0.5) ** 2).sum(axis=1) / 0.3)
    search.tell(X, y)
    search.ask()  # fits the model
    model = search.model
    best = X[int(np.argmax(y))]
    near = np.concatenate([best + 0.01, search._u_morph])
    far = np.concatenate([np.full(6, 0.9), search._u_morph])
    chosen = search._not_a_duplicate(model, np.vstack([near, far]))
    # the model's mean at a 0.01-copy of the incumbent is no better than the incumbent: take the far one
    np.testing.assert_array_equal(chosen, far)
    settings_off = ControllerSearchSettings(n_candidates=512, duplicate_radius=0.0)
    off = _search(settings_off, seed=5)
    off.tell(X, y)
    off.ask()
    np.testing.assert_array_equal(off._not_a_duplicate(off.model, np.vstack([near, far])), near)


def test_trust_region_doubles_on_successes_halves_on_failures_and_restarts():
    tr = TrustRegion(
        length=0.8, length_init=0.8, length_min=0.1, length_max=1.6, success_tol=3, failure_tol=2
    )
    tr.tell(0.0)
    for y in (1.0, 2.0, 3.0):
        tr.tell(y)
    assert tr.length == 1.6
    for _ in range(2):
        tr.tell(0.0)
    assert tr.length == 0.8
    for _ in range(6):
        tr.tell(0.0)
    assert tr.length == 0.1
    tr.tell(0.0), tr.tell(0.0)
    assert tr.length == 0.8  # below length_min: start over


def test_trust_region_box_is_inside_the_cube_and_longer_along_smooth_dimensions():
    tr = TrustRegion(
        length=0.4, length_init=0.4, length_min=0.01, length_max=1.6, success_tol=3, failure_tol=4
    )
    lo, hi = tr.box(np.array([0.05, 0.5, 0.5]), np.array([1.0, 2.0, 0.5]))  # geometric mean 1
    assert np.all(lo >= 0) and np.all(hi <= 1)
    assert lo[0] == 0.0  # clipped at the bound
    widths = hi[1:] - lo[1:]
    assert widths[0] > widths[1]
    np.testing.assert_allclose(widths, 0.4 * np.array([2.0, 0.5]), rtol=1e-12)


def test_maximiser_stays_inside_a_box():
    lower, upper = np.array([0.2, 0.3]), np.array([0.4, 0.9])

    def f(P):
        return -((P - 1.0) ** 2).sum(axis=1)  # the unconstrained maximum is outside the box

    points, _ = ranked_maxima(f, 2, np.random.default_rng(0), n_candidates=64, box=(lower, upper))
    assert np.all(points >= lower - 1e-12) and np.all(points <= upper + 1e-12)
    np.testing.assert_allclose(points[0], upper, atol=1e-6)


@pytest.mark.parametrize(
    ("box", "match"),
    [
        ((np.zeros(2), np.ones(3)), "shape"),
        ((np.array([0.5, 0.0]), np.array([0.4, 1.0])), "lower <= upper"),
        ((np.array([-0.1, 0.0]), np.ones(2)), "lower <= upper"),
    ],
)
def test_bad_boxes_raise(box, match):
    with pytest.raises(ValueError, match=match):
        ranked_maxima(lambda P: P.sum(axis=1), 2, np.random.default_rng(0), box=box)
