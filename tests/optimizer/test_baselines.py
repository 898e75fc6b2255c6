"""Baselines: one ask/tell shape, CMA-ES progress and bookkeeping, reproducibility, bad input."""

import numpy as np
import pytest

from optimizer import (
    PAPER_CONTROLLER_SPACE,
    PAPER_MORPHOLOGY_SPACE,
    CmaEs,
    Param,
    RandomSearch,
    Space,
    StandardBo,
)

JOINT = PAPER_CONTROLLER_SPACE.concat(PAPER_MORPHOLOGY_SPACE)
BOX = Space(tuple(Param(f"x{i}", -2.0, 3.0) for i in range(5)))
CENTRE = np.array([0.4, -1.0, 2.0, 0.0, 1.5])


def sphere_reward(x):
    return -float(((x - CENTRE) ** 2).sum())


def _run(opt, n, f=sphere_reward):
    history = []
    for _ in range(n):
        x = opt.ask()
        y = f(x)
        opt.tell(x, y)
        history.append(y)
    return history


def test_random_search_is_uniform_in_bounds_and_reproducible():
    a = [RandomSearch(JOINT, np.random.default_rng(0)).ask() for _ in range(3)]
    rs = RandomSearch(JOINT, np.random.default_rng(0))
    pts = np.array([rs.ask() for _ in range(300)])
    JOINT.validate(pts)
    assert np.allclose(pts[0], a[0])
    assert np.all(np.abs(JOINT.to_unit(pts).mean(0) - 0.5) < 0.08)


def test_cmaes_improves_on_a_sphere():
    es = CmaEs(BOX, np.random.default_rng(1))
    hist = _run(es, 30 * es.popsize)
    first, last = max(hist[: es.popsize]), max(hist[-es.popsize :])
    assert last > -1e-2 and last > first + 1.0
    assert es.best()[1] == pytest.approx(max(hist))
    assert es.popsize == 4 + int(3 * np.log(5))


def test_cmaes_paper_compat_scale_and_local_search():
    es = CmaEs(BOX, np.random.default_rng(2), paper_compat=True)
    pts = np.array([es.ask() for _ in range(es.popsize)])
    BOX.validate(pts)
    # sigma0 = 0.6 on a 0-100 scale: the first generation is a tight cloud around a random x0
    assert np.max(np.ptp(BOX.to_unit(pts), axis=0)) < 0.1


def test_cmaes_tells_in_any_order_and_rejects_strangers():
    es = CmaEs(BOX, np.random.default_rng(3), popsize=4)
    pts = [es.ask() for _ in range(4)]
    with pytest.raises(RuntimeError, match="outstanding"):
        es.ask()
    with pytest.raises(ValueError, match="not an outstanding point"):
        es.tell(np.zeros(5), 1.0)
    for x in reversed(pts):
        es.tell(x, sphere_reward(x))
    with pytest.raises(ValueError, match="not an outstanding point"):
        es.tell(pts[0], 0.0)  # already told
    nxt = es.ask()  # a new generation
    assert not any(np.allclose(nxt, p) for p in pts)


def test_cmaes_is_reproducible_and_leaves_global_numpy_random_alone():
    np.random.seed(123)
    state = np.random.get_state()[1].copy()
    a = _run(CmaEs(BOX, np.random.default_rng(4)), 25)
    np.random.rand(7)  # perturbing global state must not change anything
    b = _run(CmaEs(BOX, np.random.default_rng(4)), 25)
    assert a == b
    np.random.seed(123)
    assert np.array_equal(np.random.get_state()[1], state)


def test_standard_bo_starts_random_then_models_and_is_reproducible():
    def make():
        return StandardBo(BOX, np.random.default_rng(5), n_init=3, n_candidates=128)

    a, b = _run(make(), 6), _run(make(), 6)
    assert a == b
    bo = make()
    _run(bo, 6)
    assert bo.n_told == 6 and bo._gp.is_fitted


@pytest.mark.parametrize("cls", [RandomSearch, CmaEs, StandardBo])
def test_bad_tells_raise(cls):
    opt = cls(BOX, np.random.default_rng(6))
    x = opt.ask()
    with pytest.raises(ValueError, match="finite"):
        opt.tell(x, float("nan"))
    with pytest.raises(ValueError, match="number"):
        opt.tell(x, "good")
    with pytest.raises(ValueError, match="outside its bounds"):
        opt.tell(x + 10.0, 1.0)
    with pytest.raises(ValueError, match="one"):
        opt.tell(np.vstack([x, x]), 1.0)
    assert opt.best() is None


def test_bad_constructor_arguments_raise():
    with pytest.raises(ValueError, match="Space"):
        RandomSearch([(0, 1)], np.random.default_rng(0))
    with pytest.raises(ValueError, match="Generator"):
        RandomSearch(BOX, 0)
    with pytest.raises(ValueError, match="sigma0"):
        CmaEs(BOX, np.random.default_rng(0), sigma0=0)
    with pytest.raises(ValueError, match="popsize"):
        CmaEs(BOX, np.random.default_rng(0), popsize=1)
    with pytest.raises(ValueError, match="n_init"):
        StandardBo(BOX, np.random.default_rng(0), n_init=0)
