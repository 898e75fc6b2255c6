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


def _rising_run(settings, n=30, seed=0):
    """Proposals ``(n, 6)`` of one robot on an objective that rises towards the face ``c0 = 1``."""
    search = _search(settings, seed=seed)
    for _ in range(n):
        x = search.ask()
        search.tell(x, float(x[0] - 0.3 * ((x[1:] - 0.5) ** 2).sum()))
    return np.array([search.own_trials()[0]])[0], search


def test_face_candidates_let_the_search_reach_an_optimum_on_a_bound():
    """Sobol points of the trust region never lie on a face; the face candidates do, and only where
    the region touches it, so an optimum on a bound is reached exactly and nothing else is snapped."""
    with_faces, _ = _rising_run(FAST)
    without, _ = _rising_run(ControllerSearchSettings(n_candidates=512, n_restarts_start=1, face_share=0.0))
    assert (with_faces[5:, 0] == 1.0).sum() >= 3
    assert (without[5:, 0] == 1.0).sum() == 0
    assert with_faces[5:, 0].max() == 1.0 and without[5:, 0].max() < 1.0
    # the interior coordinates keep to the inside on most proposals
    assert _bound_share(with_faces[5:, 1:]) <= 0.10


def test_face_candidates_only_near_faces_the_region_touches():
    search = _search(seed=2)
    base = np.random.default_rng(3).random((400, 6))
    lower = np.array([0.0, 0.2, 0.2, 0.2, 0.0, 0.2])
    upper = np.array([0.8, 0.8, 1.0, 0.8, 1.0, 0.8])
    F = search._face_candidates(base, lower, upper)
    kept = base[: FAST.n_thompson_candidates // 4]
    assert 0 < F.shape[0] <= kept.shape[0]
    # only dims 0 (lower face), 2 (upper face) and 4 (both faces) move, by at most face_snap_distance
    for row in F:
        origin = kept[int(np.argmax((kept == row).sum(axis=1)))]
        diff = np.flatnonzero(row != origin)
        assert diff.size and set(diff) <= {0, 2, 4}
        assert np.all(np.abs(row[diff] - origin[diff]) <= FAST.face_snap_distance)
        assert np.all(row[diff] == np.where(origin[diff] < 0.5, 0.0, 1.0))
    assert search._face_candidates(base, np.full(6, 0.1), np.full(6, 0.9)).shape[0] == 0
    with pytest.raises(ValueError, match="face_share"):
        ControllerSearchSettings(face_snap_prob=1.5)


def test_the_wafer_level_falls_back_to_a_space_filling_batch_only_when_the_data_can_tell():
    from optimizer import propose_batch
    from optimizer.signal import can_judge

    assert next(n for n in range(1, 12) if can_judge(n)) == 6
    bounds = np.array([[0.7, 1.4]] * 3)
    rng = np.random.default_rng(31)
    # one wafer of 5: too few points for the no-signal test, so the paper's model decides
    X5 = 0.7 + 0.7 * rng.random((5, 3))
    y5 = np.array([10.6, 8.3, 24.2, 22.5, 17.9])
    a = propose_batch(X5, y5, bounds, 5, np.random.default_rng(1), no_signal_fallback=True)
    b = propose_batch(X5, y5, bounds, 5, np.random.default_rng(1), no_signal_fallback=False)
    np.testing.assert_array_equal(a, b)
    # three wafers of pure noise: a Sobol batch, none of it on a face of the box
    X15 = 0.7 + 0.7 * rng.random((15, 3))
    y15 = 0.01 * rng.standard_normal(15)
    c = propose_batch(X15, y15, bounds, 5, np.random.default_rng(2), no_signal_fallback=True)
    d = propose_batch(X15, y15, bounds, 5, np.random.default_rng(2), no_signal_fallback=False)
    assert not np.array_equal(c, d)
    U = (c - 0.7) / 0.7
    assert _bound_share(U) == 0.0
