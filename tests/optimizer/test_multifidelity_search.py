"""ControllerSearch with simulated trials (issue 15, docs/algorithm.md §9).

(1) without simulated trials nothing changes; (2) a simulation that reality follows up to an affine
map saves physical trials; (3) a simulation unrelated to reality is recognised (small learned
correlation) and costs no regret; (4) bad input.
"""

import numpy as np
import pytest

from optimizer import (
    PHYSICAL,
    SIMULATED,
    ControllerSearch,
    ControllerSearchSettings,
    CrossFidelityGP,
    GaussianProcess,
    Param,
    Space,
)

MORPH = Space((Param("m0", 0.0, 1.0),))
FAST = ControllerSearchSettings(n_restarts_start=1, n_restarts_refit=0, n_thompson_candidates=256)
SEEDS = range(6)


def _search(ctrl, *, seed, contextual=False, n_init=5, settings=FAST, morphology=0.5):
    return ControllerSearch(
        controller_space=ctrl,
        morphology_space=MORPH,
        morphology=np.array([morphology]),
        contextual=contextual,
        n_init=n_init,
        rng=np.random.default_rng(seed),
        settings=settings,
    )


# -- (1) no simulated trials: the search of before ----------------------------------------------------------
CTRL2 = Space((Param("c0", 0.0, 1.0), Param("c1", -2.0, 2.0)))
# The proposals of the commit before multi-fidelity (21f8536) for _golden_run(contextual, "default"):
# the fidelity path must neither change the code path nor draw a random number when all trials are
# physical.
GOLDEN = {
    False: [
        [0.12857020276919962, -0.00288855023954016],
        [0.6014983576233575, -1.8852439665122218],
        [0.14792608457745593, 1.712844091841478],
        [0.5623673191294074, -1.441310539841652],
        [0.0624837689101696, 0.6880921944975853],
        [0.49379921797662973, -0.5736446380615234],
        [0.9936524871736765, 1.320391334593296],
        [0.8123983601108193, -0.41569584608078003],
    ],
    True: [
        [0.4710089173167944, 0.28245581453786794],
        [0.41313967667520046, -0.3019850975468148],
        [0.03215515334159136, 0.18851817942490534],
        [0.6233238475397229, 0.5123532122601411],
        [0.6440063724294305, 0.1605196684744037],
        [0.44493708379103825, -0.05156382435648443],
        [0.39611326665070246, 0.2773037970162666],
        [0.3583982173951754, 0.644047086188229],
    ],
}


def _golden_reward(x, m):
    u = CTRL2.to_unit(np.atleast_2d(x))
    return -((u - np.array([0.3 + 0.4 * m, 0.6])) ** 2).sum(1)


def _golden_run(contextual, how):
    """8 proposals of a search told 12 trials of two other robots, then its own; ``how`` passes the
    fidelity: not at all, as the name, as per-trial codes; ``"sim_elsewhere"`` also tells simulated
    trials of another morphology (a non-contextual search drops them)."""
    # tr_length_init as it was at 21f8536 (the default became 0.4 later): GOLDEN is that commit's search
    settings = ControllerSearchSettings(
        n_restarts_start=1, n_restarts_refit=0, n_thompson_candidates=128, tr_length_init=0.8
    )
    s = ControllerSearch(
        controller_space=CTRL2,
        morphology_space=MORPH,
        morphology=np.array([0.4]),
        contextual=contextual,
        n_init=3,
        rng=np.random.default_rng(11),
        settings=settings,
    )
    kw = {"default": {}, "name": {"fidelity": "physical"}}.get(how, {})
    rng = np.random.default_rng(5)
    for mc in (0.1, 0.9):
        C = CTRL2.from_unit(rng.random((6, 2)))
        extra = {"fidelity": [PHYSICAL] * 6} if how == "codes" else kw
        s.tell(C, _golden_reward(C, mc), morphology=[mc], **extra)
    if how == "sim_elsewhere":
        s.tell(CTRL2.from_unit(np.full((4, 2), 0.5)), np.ones(4), morphology=[0.7], fidelity="simulated")
    xs = []
    for _ in range(8):
        x = s.ask()
        extra = {"fidelity": np.array([PHYSICAL])} if how == "codes" else kw
        s.tell(x, float(_golden_reward(x, 0.4)[0]), **extra)
        xs.append(x)
    return np.array(xs), s


@pytest.mark.parametrize("contextual", [False, True])
def test_without_simulated_trials_the_proposals_are_those_of_the_search_before(contextual):
    ref, plain = _golden_run(contextual, "default")
    # bit for bit on this machine; the tolerance only forgives a BLAS rounding elsewhere (a changed
    # code path or random stream gives other proposals altogether)
    np.testing.assert_allclose(ref, GOLDEN[contextual], rtol=0, atol=1e-9)
    hows = ["name", "codes"] + ([] if contextual else ["sim_elsewhere"])
    for how in hows:
        xs, s = _golden_run(contextual, how)
        np.testing.assert_array_equal(xs, ref)
        assert s.model_info() == plain.model_info()
    assert type(plain.model) is GaussianProcess and plain.correlation is None
    info = plain.model_info()
    assert info["n_simulated"] == 0 and info["correlation"] is None
    assert info["cross_fidelity_hyperparameters"] is None


# -- toy campaign: a bump in a 3-D controller box ----------------------------------------------------------
CTRL3 = Space(tuple(Param(f"c{i}", 0.0, 1.0) for i in range(3)))
PEAK = np.array([0.72, 0.3, 0.6])
_GRID = np.vstack([np.random.default_rng(99).random((20000, 3)), PEAK])


def _sim_bump(u):
    return np.exp(-((np.atleast_2d(u) - PEAK) ** 2).sum(1) / (2 * 0.2**2))


def _physical(u):
    """Reality: the simulation through an affine map (another offset and gain)."""
    return 3.0 * _sim_bump(u) - 5.0


def _unrelated(u):
    """A simulation that disagrees with reality: uncorrelated with it over the box (corr 0.001), its
    optimum at c1 = 0.56 where the physical reward is 43 % of its range below the top."""
    return np.sin(6.0 * (np.atleast_2d(u)[:, 1] - 0.3))


OPT, LOW = float(_physical(_GRID).max()), float(_physical(_GRID).min())


def _campaign(seed, simulation, *, n_sim=40, budget=20, n_init=5):
    """Physical rewards of ``budget`` asks of a non-contextual search told ``n_sim`` simulated trials
    of this robot first (uniform controllers, ``simulation`` + noise 0.01); physical noise 0.01."""
    rng = np.random.default_rng(1000 + seed)
    s = _search(CTRL3, seed=seed, n_init=n_init)
    if n_sim:
        U = rng.random((n_sim, 3))
        s.tell(CTRL3.from_unit(U), simulation(U) + 0.01 * rng.standard_normal(n_sim), fidelity="simulated")
    ys = []
    for _ in range(budget):
        x = s.ask()
        y = float(_physical(CTRL3.to_unit(x))[0] + 0.01 * rng.standard_normal())
        s.tell(x, y)
        ys.append(y)
    return np.array(ys), s


def _trials_to_near_optimum(ys, budget):
    """Physical trials until one is within 10 % of the reward range of the optimum (budget + 1 if none)."""
    hit = np.flatnonzero(ys >= OPT - 0.1 * (OPT - LOW))
    return int(hit[0]) + 1 if hit.size else budget + 1


# -- (2) a related simulation saves physical trials ------------------------------------------------------------
def test_a_simulation_that_reality_follows_saves_physical_trials():
    budget = 20
    with_sim, without = [], []
    for seed in SEEDS:
        ys, s = _campaign(seed, _sim_bump, budget=budget)
        with_sim.append(_trials_to_near_optimum(ys, budget))
        assert isinstance(s.model, CrossFidelityGP) and s.n_simulated == 40 and s.n_own == budget
        assert s.correlation is not None and s.correlation > 0.3  # measured 0.52-0.74
        assert s.model_info()["correlation"] == s.correlation
        ys, s = _campaign(seed, _sim_bump, n_sim=0, budget=budget)
        without.append(_trials_to_near_optimum(ys, budget))
        assert isinstance(s.model, GaussianProcess) and s.correlation is None
    # measured (seeds 0-5): with 40 simulated trials 8, 1, 7, 6, 9, 7 physical trials (mean 6.3; 9, 6,
    # 11, 6, 7, 11 = 8.3 without the simulated start, simulated_starts = 0); physical only 20, 16, 18,
    # 12, 15, 21 (mean 17.0, the 21 = not within the budget of 20)
    assert max(with_sim) <= 14
    assert np.mean(with_sim) < 0.65 * np.mean(without)


# -- (3) an unrelated simulation: the correlation falls and the search is no worse ------------------------------
def test_an_unrelated_simulation_is_recognised_and_costs_no_regret():
    # Eight random physical trials first: the correlation is learned from the physical trials, and
    # those a search chooses cluster around its incumbent, where any two smooth functions look alike
    # (with the default five, |rho| came out 0.04-0.34 over these seeds, regret mean 0.046 vs 0.039).
    budget = 20
    regret = {"cross": [], "physical": []}
    rhos = []
    for seed in SEEDS:
        for arm, n_sim in (("cross", 40), ("physical", 0)):
            ys, s = _campaign(seed, _unrelated, n_sim=n_sim, budget=budget, n_init=8)
            regret[arm].append((OPT - ys.max()) / (OPT - LOW))
            if n_sim:
                assert s.correlation is not None
                rhos.append(s.correlation)
    # measured (seeds 0-5): regret (share of the reward range) with the simulation 0.049, 0.013, 0.054,
    # 0.010, 0.020, 0.048 (mean 0.032; without the simulated start 0.020), physical only 0.075, 0.035,
    # 0.027, 0.007, 0.002, 0.007 (mean 0.026)
    assert max(abs(r) for r in rhos) < 0.3
    assert np.mean(regret["cross"]) < np.mean(regret["physical"]) + 0.03
    assert max(regret["cross"]) < 0.2


# -- the other paths -----------------------------------------------------------------------------------------
def test_contextual_search_uses_simulated_trials_of_other_morphologies_and_ucb_works():
    settings = ControllerSearchSettings(
        n_restarts_start=1, n_restarts_refit=0, acquisition="ucb", n_candidates=256, n_polish=2
    )
    s = _search(CTRL3, seed=3, contextual=True, settings=settings, morphology=0.4)
    rng = np.random.default_rng(4)
    for mc in (0.1, 0.6, 0.9):  # simulated trials of three other morphologies, physical of one
        U = rng.random((10, 3))
        s.tell(CTRL3.from_unit(U), _sim_bump(U), morphology=[mc], fidelity="simulated")
    U = rng.random((6, 3))
    s.tell(CTRL3.from_unit(U), _physical(U), morphology=[0.6])
    assert s.n_simulated == 30 and s.n_shared == 6 and not s.in_random_phase()
    for _ in range(3):
        x = s.ask()
        CTRL3.validate(x)
        s.tell(x, float(_physical(CTRL3.to_unit(x))[0]))
    info = s.model_info()
    assert (
        info["n_model_simulated"] == 30 and info["n_model_points"] == 30 + 6 + 2
    )  # the last trial enters at the next ask
    assert isinstance(s.model, CrossFidelityGP) and -1.0 < info["correlation"] < 1.0
    assert s.cross_fidelity_hyperparameters is not None and s.hyperparameters is None
    # a non-contextual search keeps only this robot's simulated trials; one tell may mix fidelities
    t = _search(CTRL3, seed=3)
    t.tell(CTRL3.from_unit(U[:2]), [1.0, 2.0], morphology=[0.6], fidelity="simulated")
    t.tell(CTRL3.from_unit(U[:3]), [1.0, 2.0, 3.0], fidelity=["simulated", "physical", SIMULATED])
    assert t.n_simulated == 2 and t.n_own == 1 and t.best()[1] == 2.0
    assert t.trust_region.best == 2.0  # simulated trials never move the trust region


def test_simulated_trials_cap_and_fit_subset():
    settings = ControllerSearchSettings(
        n_restarts_start=0, n_restarts_refit=0, max_simulated_points=50, fit_max_simulated_points=20
    )
    s = _search(CTRL3, seed=0, settings=settings)
    rng = np.random.default_rng(0)
    U = rng.random((200, 3))
    s.tell(CTRL3.from_unit(U), _sim_bump(U), fidelity="simulated")
    U = rng.random((6, 3))
    s.tell(CTRL3.from_unit(U), _physical(U))
    model = s.refit()
    assert isinstance(model, CrossFidelityGP)
    assert model.fit_info_["n_sim"] == 50 and model.fit_info_["n_physical"] == 6
    assert model.fit_info_["n_fit"] == 20 + 6
    x = s.ask()  # between refits the next physical trial enters by conditioning
    s.tell(x, float(_physical(CTRL3.to_unit(x))[0]))
    s.ask()
    assert s.model.n_train == 57 and s.model.fit_info_["conditioned"] == 1


# -- (4) bad input ---------------------------------------------------------------------------------------------
def test_bad_fidelities_and_lengths_raise_clear_errors():
    s = _search(CTRL3, seed=0)
    x = np.full((3, 3), 0.5)
    for bad in ("real", "Simulated", 2, -1, True, 0.0, None):
        with pytest.raises(ValueError, match=r"fidelity must be 'simulated' or 'physical'.*got"):
            s.tell(x, [1.0, 2.0, 3.0], fidelity=bad)
    with pytest.raises(ValueError, match=r"got 'sim' for trial #1"):
        s.tell(x, [1.0, 2.0, 3.0], fidelity=["physical", "sim", "physical"])
    with pytest.raises(
        ValueError, match=r"got 3 controllers: fidelity must be one value or .* one per trial \(3\)"
    ):
        s.tell(x, [1.0, 2.0, 3.0], fidelity=["physical", "simulated"])
    with pytest.raises(ValueError, match=r"got 3 controllers but 2 rewards"):
        s.tell(x, [1.0, 2.0], fidelity="simulated")
    with pytest.raises(ValueError, match=r"got 3 controllers but 2 morphologies"):
        s.tell(x, [1.0, 2.0, 3.0], morphology=[[0.1], [0.2]], fidelity="simulated")
    assert s.n_simulated == 0 and s.n_own == 0  # nothing was kept from a refused call
    with pytest.raises(ValueError, match="fit_max_simulated_points"):
        ControllerSearchSettings(max_simulated_points=10, fit_max_simulated_points=20)
    with pytest.raises(ValueError, match="warm_start must be"):
        ControllerSearch(
            controller_space=CTRL3,
            morphology_space=MORPH,
            morphology=np.array([0.5]),
            contextual=False,
            rng=np.random.default_rng(0),
            warm_start={"correlation": 0.5},
        )


# -- simulated starts -----------------------------------------------------------------------------------------
def test_a_robot_with_simulated_trials_starts_from_its_best_simulated_controllers() -> None:
    """The first ``simulated_starts`` physical trials are the robot's best simulated controllers, best
    first, skipping one already run physically; then the random start fills ``n_init``; without its own
    simulated trials (or with ``simulated_starts = 0``) the first proposal is the random one of before."""
    ctrl = CTRL2
    X = np.array([[0.1, 0.0], [0.9, 1.5], [0.5, -1.0], [0.3, 1.0]])
    y = np.array([1.0, 4.0, 3.0, 2.0])
    default = _search(ctrl, seed=3)
    default.tell(X, y, fidelity="simulated")
    np.testing.assert_allclose(default.ask(), X[1])  # one start by default
    default.tell(X[1], 3.5)
    assert not np.allclose(default.ask(), X[2])  # then the random start
    three = ControllerSearchSettings(n_restarts_start=1, n_restarts_refit=0, simulated_starts=3)
    s = _search(ctrl, seed=3, settings=three)
    s.tell(X, y, fidelity="simulated")
    first = s.ask()
    np.testing.assert_allclose(first, X[1])
    s.tell(first, 3.5)
    s.tell(X[2], 2.5)  # the second best was already run on the stand (another operator's trial)
    second = s.ask()
    np.testing.assert_allclose(second, X[3])  # so the third best comes next
    s.tell(second, 1.5)
    assert s.n_own == 3 and s.in_random_phase()  # 3 of n_init = 5: two random trials follow
    third = s.ask()
    assert np.min(np.linalg.norm(ctrl.to_unit(X) - ctrl.to_unit(third), axis=1)) > 1e-6
    plain = _search(ctrl, seed=3).ask()
    off = _search(ctrl, seed=3, settings=ControllerSearchSettings(simulated_starts=0, n_restarts_start=1))
    off.tell(X, y, fidelity="simulated")
    np.testing.assert_allclose(off.ask(), plain)
    other = _search(ctrl, seed=3, contextual=True)
    other.tell(X, y, morphology=np.array([0.2]), fidelity="simulated")  # another morphology's
    np.testing.assert_allclose(other.ask(), _search(ctrl, seed=3, contextual=True).ask())
