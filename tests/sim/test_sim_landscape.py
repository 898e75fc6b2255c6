"""A small version of the landscape check (``fabloop bench sim --landscape`` runs 200 x 3)."""

import numpy as np
import pytest

from sim.config import SimConfig
from sim.cpg import CONTROLLER_PARAMS
from sim.landscape import DEFAULT_MORPHOLOGIES, Landscape, sample_landscape, spearman, uniform_controllers


def test_uniform_controllers_fill_the_box():
    c = uniform_controllers(500, np.random.default_rng(0))
    lo = np.array([p.low for p in CONTROLLER_PARAMS])
    hi = np.array([p.high for p in CONTROLLER_PARAMS])
    assert c.shape == (500, 8) and np.all(c >= lo) and np.all(c <= hi)
    assert np.all(np.abs(c.mean(axis=0) - (lo + hi) / 2) < 0.08 * (hi - lo))
    with pytest.raises(ValueError):
        uniform_controllers(0, np.random.default_rng(0))


def test_spearman():
    a = np.array([1.0, 2.0, 3.0, 4.0])
    assert spearman(a, a**3) == pytest.approx(1.0)
    assert spearman(a, -a) == pytest.approx(-1.0)


def test_transplant_table_from_a_known_reward_matrix():
    rewards = np.array([[1.0, 4.0, 2.0], [3.0, 1.0, 2.0]])  # best: controller 1 on m0, controller 0 on m1
    land = Landscape(
        morphologies=np.ones((2, 3)),
        controllers=np.zeros((3, 8)),
        rewards=rewards,
        saturation=np.zeros((2, 3)),
        fell_over=np.zeros((2, 3), bool),
        wall_s=np.ones((2, 3)),
        config_hash="x",
    )
    assert land.best_indices() == [1, 0]
    np.testing.assert_allclose(land.transplant(), [[4.0, 1.0], [1.0, 3.0]])
    np.testing.assert_allclose(land.transplant_loss_pct(), [[0.0, -100 * 2 / 3], [-75.0, 0.0]])
    s = land.summary()
    assert s["best_controllers_distinct"] == 2
    assert s["transplant_loss_pct_mean"] == pytest.approx((-75.0 - 200 / 3) / 2)


@pytest.mark.slow
def test_landscape_spreads_and_best_controller_depends_on_morphology():
    # 30 controllers x 3 morphologies on 5-s episodes (100 control steps) to keep the test short
    land = sample_landscape(30, DEFAULT_MORPHOLOGIES, seed=0, config=SimConfig(n_control_steps=100))
    s = land.summary()
    assert land.rewards.shape == (3, 30)
    for m in s["morphologies"]:
        assert m["frac_near_zero"] < 0.5  # not all near zero
        assert m["frac_saturated"] < 0.5  # not all saturated
        assert m["reward_max"] - m["reward_p50"] > 0.25  # the best clearly beat the median (in 5 s)
        assert m["frac_fell_over"] == 0.0
    assert max(m["frac_positive"] for m in s["morphologies"]) >= 0.5
    assert s["best_controllers_distinct"] >= 2  # the best controller differs between morphologies
    assert s["transplant_loss_pct_mean"] < -20.0  # transplanting the best controller costs reward
    assert np.all(np.diag(np.array(s["transplant_loss_pct"])) == 0.0)
