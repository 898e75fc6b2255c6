"""Settings records: the defaults docs/algorithm.md §3-§5 describe, round trips, and bad values."""

import json

import pytest

from optimizer import ControllerSearchSettings, GpFitSettings, UcbSettings


@pytest.mark.parametrize(
    "obj",
    [
        UcbSettings(),
        UcbSettings(beta_schedule="constant", sqrt_beta=1.5, paper_compat=True),
        GpFitSettings(),
        GpFitSettings(noise_prior=None, n_restarts=0),
        ControllerSearchSettings(),
        ControllerSearchSettings(max_points=900, refit_every=0),
    ],
)
def test_round_trip_through_json(obj):
    data = json.loads(json.dumps(obj.to_dict()))
    assert type(obj).from_dict(data) == obj


def test_defaults_match_the_spec():
    u = UcbSettings()
    assert (u.beta_schedule, u.nu, u.delta, u.sqrt_beta, u.paper_compat) == ("brochu", 0.1, 0.1, 2.0, False)
    g = GpFitSettings()
    assert g.lengthscale_bounds == (0.01, 10.0)
    assert g.signal_variance_bounds == (0.05, 20.0)
    assert g.noise_variance_bounds == (1e-6, 0.5)
    assert g.lengthscale_prior == (3.0, 6.0) and g.noise_prior == (1.1, 0.05)
    assert (g.n_restarts, g.maxiter) == (4, 200)


@pytest.mark.parametrize(
    ("cls", "kwargs", "match"),
    [
        (UcbSettings, {"beta_schedule": "linear"}, "beta_schedule"),
        (UcbSettings, {"nu": 0}, "nu"),
        (UcbSettings, {"delta": 1.0}, "delta"),
        (UcbSettings, {"sqrt_beta": -1}, "sqrt_beta"),
        (UcbSettings, {"paper_compat": "yes"}, "paper_compat"),
        (GpFitSettings, {"lengthscale_bounds": (1.0, 0.1)}, "lengthscale_bounds"),
        (GpFitSettings, {"noise_prior": (0, 1)}, "noise_prior"),
        (GpFitSettings, {"maxiter": 0}, "maxiter"),
        (ControllerSearchSettings, {"max_points": 100, "fit_max_points": 200}, "fit_max_points"),
        (ControllerSearchSettings, {"nearest_fraction": 0.8, "best_fraction": 0.3}, "<= 1"),
        (ControllerSearchSettings, {"refit_every": -1}, "refit_every"),
        (ControllerSearchSettings, {"n_candidates": 1.5}, "n_candidates"),
    ],
)
def test_bad_values_raise(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(**kwargs)


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown UcbSettings keys"):
        UcbSettings.from_dict({"nu": 0.1, "kappa": 2})
    with pytest.raises(ValueError, match="mapping"):
        ControllerSearchSettings.from_dict([1, 2])
