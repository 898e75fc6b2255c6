"""``fabloop bench optimizer``: the synthetic campaign problem and the command wiring (the run itself is
exercised by hand; it takes minutes)."""

import numpy as np
import typer
from typer.testing import CliRunner

from fabloop.bench import optimizer as bench


def test_campaign_reward_peaks_at_the_best_controller_of_each_morphology():
    rng = np.random.default_rng(0)
    M = rng.random((20, 3))
    C_star = bench.best_controller(M)
    assert C_star.shape == (20, 8) and np.all((C_star > 0) & (C_star < 1))
    assert np.allclose(bench.campaign_reward(C_star, M), bench.best_reward(M))
    others = np.clip(C_star + 0.05 * rng.standard_normal((20, 8)), 0, 1)
    assert np.all(bench.campaign_reward(others, M) < bench.best_reward(M))


def test_synthetic_campaign_shapes_and_robot_blocks():
    Uc, Um, y = bench.synthetic_campaign(120, np.random.default_rng(1))
    assert Uc.shape == (120, 8) and Um.shape == (120, 3) and y.shape == (120,)
    assert len(np.unique(Um[:, 0])) == 3  # ceil(120 / 50) robots
    assert np.all((Uc >= 0) & (Uc <= 1))


def test_command_is_registered_with_its_options():
    app = typer.Typer()
    bench.register(app)

    @app.command("noop")
    def _noop() -> None:  # a second command keeps typer from collapsing the group
        pass

    result = CliRunner().invoke(app, ["optimizer", "--help"])
    assert result.exit_code == 0
    assert "--json" in result.output and "--quick" in result.output
