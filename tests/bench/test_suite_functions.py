"""Every family's stated optimum is its maximum over the box (dense sampling + local optimisation)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from fabloop.bench.suite_functions import FAMILIES, make_function

TOL = 1e-9


@pytest.mark.parametrize("family", list(FAMILIES))
@pytest.mark.parametrize("instance", [0, 1, 7])
def test_no_point_beats_the_known_optimum(family: str, instance: int) -> None:
    fn = make_function(family, instance)
    d = fn.d_m + fn.d_c
    assert fn.value(fn.m_star, fn.c_star) == pytest.approx(fn.f_star, abs=1e-12)
    z_star = np.concatenate([fn.m_star, fn.c_star])
    assert np.all((z_star >= 0) & (z_star <= 1))
    assert fn.optimum_on_bound == (family == "bound")
    rng = np.random.default_rng([instance, 99])
    Z = rng.random((100_000, d))
    # Also sample near the optimum, on the faces and at the corners.
    near = np.clip(z_star + rng.normal(0, 0.05, (20_000, d)), 0, 1)
    corners = rng.integers(0, 2, (2_000, d)).astype(float)
    Z = np.vstack([Z, near, corners])
    f = fn.value(Z[:, : fn.d_m], Z[:, fn.d_m :])
    assert f.max() <= fn.f_star + TOL

    def neg(z: np.ndarray) -> float:
        return -float(fn.value(z[: fn.d_m], z[fn.d_m :]))

    starts = np.vstack([Z[np.argsort(-f)[:15]], rng.random((15, d)), near[:5]])
    for z0 in starts:
        res = minimize(neg, z0, method="L-BFGS-B", bounds=[(0.0, 1.0)] * d)
        assert -res.fun <= fn.f_star + TOL


def test_unknown_family() -> None:
    with pytest.raises(ValueError, match="unknown family"):
        make_function("nope", 0)
