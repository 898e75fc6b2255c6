"""ControllerSearch: random-init rules, refit schedule, bounded model, reproducibility, contextual transfer."""

import numpy as np
import pytest

from optimizer import (
    PAPER_CONTROLLER_SPACE,
    PAPER_MORPHOLOGY_SPACE,
    ControllerSearch,
    ControllerSearchSettings,
    GpHyperparameters,
    Param,
    Space,
)

CTRL = Space((Param("c0", 0.0, 1.0), Param("c1", 0.0, 1.0)))
MORPH = Space((Param("m0", 0.0, 1.0),))
FAST = ControllerSearchSettings(n_candidates=256, n_restarts_start=1, n_restarts_refit=0)


def reward(c, m):
    """Smooth contextual test function: the best controller moves with the morphology."""
    c, m = np.atleast_2d(c), np.atleast_2d(m)
    best = np.hstack([0.2 + 0.6 * m, 0.8 - 0.6 * m])
    return 1.0 - ((c - best) ** 2).sum(1) * 4.0


def _search(m=0.5, contextual=True, seed=0, **kw):
    kw.setdefault("settings", FAST)
    return ControllerSearch(
        controller_space=CTRL,
        morphology_space=MORPH,
        morphology=np.array([m]),
        contextual=contextual,
        rng=np.random.default_rng(seed),
        **kw,
    )


def _loop(search, n, m=0.5):
    ys = []
    for _ in range(n):
        x = search.ask()
        CTRL.validate(x)
        y = float(reward(x, [m])[0])
        search.tell(x, y)
        ys.append(y)
    return ys


def _shared(search, rng, contexts=(0.05, 0.25, 0.45, 0.85, 1.0), per=12):
    for mc in contexts:
        C = rng.random((per, 2))
        search.tell(C, reward(C, np.full((per, 1), mc)), morphology=[mc])


def test_non_contextual_random_init_counts_own_trials_and_ignores_shared_ones():
    s = _search(contextual=False, n_init=3)
    _shared(s, np.random.default_rng(1))
    assert s.n_shared == 0
    for _ in range(3):
        assert s.in_random_phase()
        _loop(s, 1)
    assert not s.in_random_phase() and s.model is None
    _loop(s, 1)
    assert s.model is not None and s.model.X_train_.shape[1] == 2  # controller only


def test_contextual_random_init_counts_shared_trials_too():
    first = _search(n_init=5)
    assert first.in_random_phase()
    later = _search(n_init=5)
    later.tell(np.full((5, 2), 0.5), np.zeros(5), morphology=[0.1])
    assert later.n_shared == 5 and not later.in_random_phase()
    _loop(later, 1)
    assert later.model.X_train_.shape[1] == 3  # [controller, morphology]
    assert np.all(later.model.X_train_[-0:, 2][:5] == pytest.approx(0.1))


def test_refit_schedule_and_incremental_updates_between_refits():
    s = _search(
        n_init=2, settings=ControllerSearchSettings(n_candidates=128, refit_every=3, n_restarts_start=0)
    )
    _loop(s, 2)  # random
    _loop(s, 1)  # first model-based ask: select + fit at 2 own trials
    assert s.n_refits == 1 and s.model.n_train == 2
    _loop(s, 1)
    assert s.n_refits == 1 and s.model.n_train == 3  # one Cholesky extension per new own trial
    assert s.model.fit_info_["conditioned"] == 1 and not s.refit_due
    _loop(s, 1)
    assert s.n_refits == 1 and s.model.n_train == 4 and s.refit_due  # 3 own trials since the refit
    _loop(s, 1)
    assert s.n_refits == 2 and s.model.n_train == 5 and "conditioned" not in s.model.fit_info_


def test_model_is_bounded_and_always_holds_the_own_trials():
    settings = ControllerSearchSettings(
        max_points=60, fit_max_points=30, n_candidates=128, n_restarts_start=0
    )
    s = _search(settings=settings)
    rng = np.random.default_rng(2)
    C, M = rng.random((400, 2)), rng.random((400, 1))
    s.tell(C, reward(C, M), morphology=M)
    _loop(s, 4)
    model = s.model
    assert model.n_train <= 60 + settings.refit_every and model.fit_info_["n_fit"] <= 30
    own_X, _ = s.own_trials()
    own_rows = np.hstack([CTRL.to_unit(own_X), np.full((len(own_X), 1), 0.5)])
    for row in own_rows[:-1]:  # the last one was told after the final ask
        assert np.any(np.all(np.isclose(model.X_train_, row), axis=1))
    info = s.model_info()
    assert info["n_shared"] == 400 and info["n_model_points"] == model.n_train


def test_same_seed_same_suggestions():
    def run():
        s = _search(seed=7)
        _shared(s, np.random.default_rng(3))
        return _loop(s, 4)

    assert run() == run()


def test_paper_spaces_in_eleven_dimensions():
    rng = np.random.default_rng(4)
    s = ControllerSearch(
        controller_space=PAPER_CONTROLLER_SPACE,
        morphology_space=PAPER_MORPHOLOGY_SPACE,
        morphology=np.array([1.0, 1.1, 0.9]),
        contextual=True,
        rng=rng,
        settings=FAST,
    )
    U = rng.random((30, 8))
    s.tell(PAPER_CONTROLLER_SPACE.from_unit(U), -((U - 0.5) ** 2).sum(1), morphology=[0.8, 1.2, 1.0])
    x = s.ask()
    PAPER_CONTROLLER_SPACE.validate(x)
    assert x.shape == (8,) and s.model.X_train_.shape == (30, 11)


def test_contextual_transfer_beats_a_from_scratch_search_on_a_new_morphology():
    budget, m_new = 8, 0.65
    gaps_ctx, gaps_scratch = [], []
    for seed in range(5):
        ctx = _search(m=m_new, seed=seed)
        _shared(ctx, np.random.default_rng(100 + seed))
        gaps_ctx.append(1.0 - max(_loop(ctx, budget, m_new)))
        scratch = _search(m=m_new, contextual=False, seed=seed)
        gaps_scratch.append(1.0 - max(_loop(scratch, budget, m_new)))
    assert np.median(gaps_ctx) < 0.5 * np.median(gaps_scratch), (gaps_ctx, gaps_scratch)


def test_best_warm_start_and_own_trials():
    h = GpHyperparameters((0.3, 0.3, 0.5), 1.0, 1e-3)
    s = _search(warm_start=h)
    assert s.best() is None and s.hyperparameters == h
    s.tell([[0.1, 0.2], [0.3, 0.4]], [1.0, 2.0])
    x, y = s.best()
    assert y == 2.0 and np.allclose(x, [0.3, 0.4])
    X, ys = s.own_trials()
    assert X.shape == (2, 2) and ys.tolist() == [1.0, 2.0]


def test_bad_input_raises():
    s = _search()
    with pytest.raises(ValueError, match="finite"):
        s.tell([0.5, 0.5], float("nan"))
    with pytest.raises(ValueError, match=r"'c1'.*outside its bounds"):
        s.tell([0.5, 1.5], 1.0)
    with pytest.raises(ValueError, match="2 controllers but 3 rewards"):
        s.tell([[0.5, 0.5], [0.1, 0.1]], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="2 controllers but 3 morphologies"):
        s.tell([[0.5, 0.5], [0.1, 0.1]], [1.0, 2.0], morphology=[[0.1], [0.2], [0.3]])
    with pytest.raises(ValueError, match="'m0'"):
        s.tell([0.5, 0.5], 1.0, morphology=[2.0])
    with pytest.raises(ValueError, match="numeric"):
        s.tell([0.5, 0.5], "high")
    with pytest.raises(ValueError, match="morphology must be one"):
        ControllerSearch(
            controller_space=CTRL, morphology_space=MORPH, morphology=[[0.5]], contextual=True,
            rng=np.random.default_rng(0),
        )  # fmt: skip
    with pytest.raises(ValueError, match="'m0'"):
        ControllerSearch(
            controller_space=CTRL, morphology_space=MORPH, morphology=[3.0], contextual=True,
            rng=np.random.default_rng(0),
        )  # fmt: skip
    with pytest.raises(ValueError, match="contextual"):
        ControllerSearch(
            controller_space=CTRL, morphology_space=MORPH, morphology=[0.5], contextual="yes",
            rng=np.random.default_rng(0),
        )  # fmt: skip
    with pytest.raises(ValueError, match="n_init"):
        _search(n_init=-1)
    with pytest.raises(RuntimeError, match="no trials"):
        _search().refit()
