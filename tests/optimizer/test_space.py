"""Spaces: validation messages, unit-cube scaling, JSON round trips and initial designs."""

import math

import numpy as np
import pytest

from optimizer import PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE, Param, Space, initial_design
from optimizer.space import BOUNDS_RTOL

SPACE = Space((Param("a", 0.0, 2.0, "m"), Param("b", -1.0, 1.0)))


def test_paper_spaces_follow_the_spec_order_and_bounds():
    assert PAPER_MORPHOLOGY_SPACE.names == ("leg_scale_front", "leg_scale_mid", "leg_scale_rear")
    assert np.allclose(PAPER_MORPHOLOGY_SPACE.bounds, [[0.7, 1.4]] * 3)
    assert {p.unit for p in PAPER_MORPHOLOGY_SPACE.params} == {"ratio"}
    assert PAPER_CONTROLLER_SPACE.names == (
        "cpg_freq", "phase_offset", "amp_vert", "amp_horiz", "offset_vert", "offset_horiz", "gain_left", "gain_right",
    )  # fmt: skip
    assert np.allclose(
        PAPER_CONTROLLER_SPACE.bounds,
        [[1, 45], [-math.pi, math.pi], [0, 0.4], [0, 0.4], [0, 0.4], [0, 0.4], [0.5, 1], [0.5, 1]],
    )
    assert PAPER_CONTROLLER_SPACE.params[0].unit == "rad/s"
    assert PAPER_CONTROLLER_SPACE.params[1].unit == "rad"
    joint = PAPER_CONTROLLER_SPACE.concat(PAPER_MORPHOLOGY_SPACE)
    assert joint.dim == 11 and joint.names[8] == "leg_scale_front"


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("", 0, 1), "non-empty"),
        (("x", 1, 1), "low"),
        (("x", 2, 1), "low"),
        (("x", 0, math.inf), "finite"),
        (("x", math.nan, 1), "finite"),
        (("x", "0", 1), "number"),
        (("x", True, 2), "number"),
    ],
)
def test_param_rejects_bad_definitions(args, match):
    with pytest.raises(ValueError, match=match):
        Param(*args)


def test_space_rejects_empty_duplicate_and_foreign_entries():
    with pytest.raises(ValueError, match="non-empty"):
        Space(())
    with pytest.raises(ValueError, match="duplicate"):
        Space((Param("a", 0, 1), Param("a", 0, 2)))
    with pytest.raises(ValueError, match="Param"):
        Space(({"name": "a"},))
    with pytest.raises(ValueError, match="duplicate"):
        SPACE.concat(SPACE)


def test_validate_names_parameter_value_and_bounds():
    with pytest.raises(ValueError, match=r"'b'.*1\.5.*\[-1, 1\]"):
        SPACE.validate([1.0, 1.5])
    with pytest.raises(ValueError, match=r"'a' of point #1 is -0\.5 m, outside its bounds \[0, 2\]"):
        SPACE.validate([[1.0, 0.0], [-0.5, 0.0]])
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match=r"'a'.*finite"):
            SPACE.validate([bad, 0.0])
    with pytest.raises(ValueError, match=r"shape \(2,\) or \(n, 2\)"):
        SPACE.validate([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="numeric"):
        SPACE.validate(["x", 0.0])


def test_validate_accepts_boundary_roundoff_and_clips_it():
    eps = 0.1 * BOUNDS_RTOL * 2.0
    out = SPACE.validate([2.0 + eps, -1.0 - eps])
    assert out.tolist() == [2.0, -1.0]


def test_unit_round_trip_keeps_shapes():
    rng = np.random.default_rng(0)
    X = SPACE.from_unit(rng.random((7, 2)))
    assert np.allclose(SPACE.from_unit(SPACE.to_unit(X)), X)
    assert SPACE.to_unit([1.0, 0.0]).tolist() == [0.5, 0.5]
    assert SPACE.from_unit([[0.0, 1.0]]).tolist() == [[0.0, 1.0]]


def test_dict_round_trip_and_errors():
    again = Space.from_dicts(SPACE.to_dicts())
    assert again == SPACE
    with pytest.raises(ValueError, match="missing keys"):
        Space.from_dicts([{"name": "a", "low": 0}])
    with pytest.raises(ValueError, match="unknown keys"):
        Space.from_dicts([{"name": "a", "low": 0, "high": 1, "scale": "log"}])
    with pytest.raises(ValueError, match="list"):
        Space.from_dicts({"name": "a", "low": 0, "high": 1})


@pytest.mark.parametrize("kind", ["sobol", "random"])
def test_initial_design_is_in_the_cube_and_reproducible(kind):
    a = initial_design(5, 3, np.random.default_rng(7), kind=kind)
    b = initial_design(5, 3, np.random.default_rng(7), kind=kind)
    c = initial_design(5, 3, np.random.default_rng(8), kind=kind)
    assert a.shape == (5, 3) and np.all((a >= 0) & (a <= 1))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_sobol_design_fills_space_better_than_random():
    from scipy.stats import qmc

    sob = [qmc.discrepancy(initial_design(32, 3, np.random.default_rng(s))) for s in range(10)]
    ran = [qmc.discrepancy(initial_design(32, 3, np.random.default_rng(s), kind="random")) for s in range(10)]
    assert np.median(sob) < 0.5 * np.median(ran)


def test_initial_design_rejects_bad_arguments():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="kind"):
        initial_design(5, 3, rng, kind="lhs")
    with pytest.raises(ValueError, match="n must be"):
        initial_design(0, 3, rng)
    with pytest.raises(ValueError, match="d must be"):
        initial_design(5, 0, rng)
    with pytest.raises(ValueError, match="Generator"):
        initial_design(5, 3, 42)
