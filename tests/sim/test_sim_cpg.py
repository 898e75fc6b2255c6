"""The CPG (docs/algorithm.md §2): phase locking, the phase offset, the encoding table, the stroke map."""

import math
import sys

import numpy as np
import pytest

from sim.cpg import (
    CONTROLLER_PARAMS,
    N_WARMUP_UPDATES,
    TRIPOD_GROUPS,
    Cpg,
    CpgParams,
    coupling_matrices,
    stroke_to_angles,
)


def wrap(a):
    """Angle(s) wrapped to (-pi, pi]."""
    return -((-np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)


def params(**kw) -> CpgParams:
    base = dict(
        cpg_freq=30.0,
        phase_offset=1.0,
        amp_vert=0.05,
        amp_horiz=0.05,
        offset_vert=0.05,
        offset_horiz=0.05,
        gain_left=1.0,
        gain_right=1.0,
    )
    base.update(kw)
    return CpgParams(**base)


def test_pure_numpy_no_simulator_import():
    import subprocess

    code = "import sim.cpg, sys; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_controller_params_order_and_bounds():
    names = [p.name for p in CONTROLLER_PARAMS]
    assert names == [
        "cpg_freq",
        "phase_offset",
        "amp_vert",
        "amp_horiz",
        "offset_vert",
        "offset_horiz",
        "gain_left",
        "gain_right",
    ]
    bounds = {p.name: (p.low, p.high) for p in CONTROLLER_PARAMS}
    assert bounds["cpg_freq"] == (1.0, 45.0)
    assert bounds["phase_offset"] == (-math.pi, math.pi)
    assert bounds["amp_vert"] == bounds["offset_horiz"] == (0.0, 0.4)
    assert bounds["gain_left"] == bounds["gain_right"] == (0.5, 1.0)


@pytest.mark.parametrize("delta", [-math.pi, -2.0, -0.7, 0.0, 0.5, 1.6, 3.0])
@pytest.mark.parametrize("freq", [1.0, 12.0, 45.0])
def test_phases_lock_to_tripod_and_offset(delta, freq):
    cpg = Cpg(params(cpg_freq=freq, phase_offset=delta, amp_vert=0.2, amp_horiz=0.1))
    phi = cpg.phi
    g = np.asarray(TRIPOD_GROUPS)
    # vertical oscillators: phi_j - phi_0 = g_j - g_0 (tripods 0 and pi apart)
    np.testing.assert_allclose(wrap(phi[:6] - phi[0] - (g - g[0])), 0.0, atol=1e-6)
    # horizontal minus vertical of the same leg -> -phase_offset
    np.testing.assert_allclose(wrap(phi[6:] - phi[:6] + delta), 0.0, atol=1e-6)


def test_phases_start_unlocked_and_lock_during_warmup():
    cold = Cpg(params(phase_offset=1.2), warmup_updates=0)
    assert cold.phi[0] == 0.01 and np.all(cold.phi[1:] == 0.0)
    assert abs(wrap(cold.phi[1] - cold.phi[0] - math.pi)) > 1.0  # not yet a tripod
    warm = Cpg(params(phase_offset=1.2))
    assert abs(wrap(warm.phi[1] - warm.phi[0] - math.pi)) < 1e-6
    assert N_WARMUP_UPDATES == 1000


def test_phase_advances_by_omega_dt_once_locked():
    cpg = Cpg(params(cpg_freq=20.0))
    before = cpg.phi.copy()
    cpg.update()
    np.testing.assert_allclose(cpg.phi - before, 20.0 * 0.05, atol=1e-9)


def test_amplitude_and_offset_stay_at_targets():
    cpg = Cpg(params(amp_vert=0.3, amp_horiz=0.1, offset_vert=0.2, offset_horiz=0.05))
    np.testing.assert_array_equal(cpg.r, [0.3] * 6 + [0.1] * 6)
    np.testing.assert_array_equal(cpg.x, [0.2] * 6 + [0.05] * 6)
    np.testing.assert_array_equal(cpg.r_dot, 0.0)


def test_filters_converge_critically_damped():
    cpg = Cpg(params(amp_vert=0.3), warmup_updates=0)
    cpg.r = np.zeros(12)  # displaced from the target
    trace = []
    for _ in range(60):
        cpg.update()
        trace.append(cpg.r[0])
    assert abs(trace[-1] - 0.3) < 1e-6
    assert max(trace) <= 0.3 + 1e-3  # no significant overshoot


def test_coupling_matrices_structure():
    W, PSI = coupling_matrices(0.8)
    assert W.shape == PSI.shape == (12, 12)
    assert np.all(W[:6, :6] == 20.0)
    for i in range(6):
        assert W[i, i + 6] == W[i + 6, i] == 20.0
        assert PSI[i, i + 6] == -0.8 and PSI[i + 6, i] == 0.8
        assert np.count_nonzero(W[i + 6]) == 1  # a horizontal oscillator sees only its own leg
    g = np.asarray(TRIPOD_GROUPS)
    np.testing.assert_allclose(PSI[:6, :6], g[None, :] - g[:, None])


def _set_state(cpg: Cpg, phi_v: float, phi_h: float) -> None:
    cpg.phi = np.array([phi_v] * 6 + [phi_h] * 6)


# (v rising, h rising) -> phases: rising means -r sin(phi) > 0, i.e. sin(phi) < 0
RISING, FALLING = -1.0, 1.0  # phases with sin < 0 (rising) and sin > 0 (falling)


@pytest.mark.parametrize(
    ("phi_v", "phi_h", "expect_v", "expect_h"),
    [
        (RISING, RISING, "o", "o"),
        (FALLING, RISING, "max", "o"),
        (FALLING, FALLING, "max", "max"),
        (RISING, FALLING, "o", "min"),
    ],
)
def test_encoding_table(phi_v, phi_h, expect_v, expect_h):
    cpg = Cpg(params(amp_vert=0.2, amp_horiz=0.15, offset_vert=0.1, offset_horiz=0.3), warmup_updates=0)
    _set_state(cpg, phi_v, phi_h)
    cmd_v, cmd_h = cpg.encode()
    o_v, o_h = 0.1 + 0.2 * math.cos(phi_v), 0.3 + 0.15 * math.cos(phi_h)
    want_v = {"o": o_v, "max": 0.1 + 0.2}[expect_v]
    want_h = {"o": o_h, "max": 0.3 + 0.15, "min": 0.3 - 0.15}[expect_h]
    np.testing.assert_allclose(cmd_v, want_v)
    np.testing.assert_allclose(cmd_h, want_h)


def test_encoding_zero_amplitude_holds_offsets():
    cpg = Cpg(params(amp_vert=0.0, amp_horiz=0.0, offset_vert=0.07, offset_horiz=0.02))
    for _ in range(5):
        cmd_v, cmd_h = cpg.encode()
        np.testing.assert_allclose(cmd_v, 0.07, rtol=0, atol=1e-15)
        np.testing.assert_allclose(cmd_h, 0.02, rtol=0, atol=1e-15)
        cpg.update()


def test_motor_targets_apply_side_gains_with_minus_sign():
    cpg = Cpg(params(gain_left=0.5, gain_right=0.8))
    cmd_v, cmd_h = cpg.encode()
    t_v, t_h = cpg.motor_targets()
    np.testing.assert_allclose(t_v[:3], -0.5 * cmd_v[:3])
    np.testing.assert_allclose(t_v[3:], -0.8 * cmd_v[3:])
    np.testing.assert_allclose(t_h[3:], -0.8 * cmd_h[3:])


def test_stroke_mapping_both_polarities_and_saturation():
    t_v = -np.array([-0.05, 0.0, 0.025, 0.05, 0.1, 0.3])
    t_h = -np.array([0.0, 0.05, 0.1, 0.2, -0.1, 0.075])
    kw = dict(stroke_m=0.1, lift_max_rad=0.5, swing_max_rad=0.35)
    lift, swing, sat = stroke_to_angles(t_v, t_h, polarity="literal", **kw)
    np.testing.assert_allclose(lift, [0.0, 0.0, 0.125, 0.25, 0.5, 0.5])
    np.testing.assert_allclose(swing, [-0.35, 0.0, 0.35, 0.35, -0.35, 0.175])
    assert sat.tolist() == [True, False, False, False, False, True, False, False, False, True, True, False]
    lift_p, swing_p, sat_p = stroke_to_angles(t_v, t_h, polarity="power_stroke", **kw)
    np.testing.assert_allclose(lift_p, 0.5 - lift)  # a full stroke puts the foot down
    np.testing.assert_allclose(swing_p, -swing)  # ... and back
    assert sat_p.tolist() == sat.tolist()
    with pytest.raises(ValueError, match="polarity"):
        stroke_to_angles(t_v, t_h, polarity="sideways", **kw)


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ([30.0, 0.0, 0.1, 0.1, 0.1, 0.1, 1.0], "needs 8 values"),
        ([30.0, 0.0, 0.1, 0.1, 0.1, 0.1, 1.0, 1.0, 1.0], "needs 8 values"),
        ([46.0, 0.0, 0.1, 0.1, 0.1, 0.1, 1.0, 1.0], r"cpg_freq=46 is out of bounds \(cpg_freq in \[1, 45\]"),
        ([30.0, 3.2, 0.1, 0.1, 0.1, 0.1, 1.0, 1.0], "phase_offset=3.2 is out of bounds"),
        (
            [30.0, 0.0, 0.1, -0.01, 0.1, 0.1, 1.0, 1.0],
            r"amp_horiz=-0.01 is out of bounds \(amp_horiz in \[0, 0.4\]",
        ),
        (
            [30.0, 0.0, 0.1, 0.1, 0.1, 0.1, 0.4, 1.0],
            r"gain_left=0.4 is out of bounds \(gain_left in \[0.5, 1\]",
        ),
        ([30.0, float("nan"), 0.1, 0.1, 0.1, 0.1, 1.0, 1.0], "phase_offset must be finite"),
        ([30.0, 0.0, 0.1, 0.1, float("inf"), 0.1, 1.0, 1.0], "offset_vert must be finite"),
        ([30.0, 0.0, "a", 0.1, 0.1, 0.1, 1.0, 1.0], "amp_vert must be a number"),
        ("30,0,0.1", "got a string"),
    ],
)
def test_bad_controller_values_name_the_parameter(values, match):
    with pytest.raises(ValueError, match=match):
        CpgParams.from_sequence(values)


def test_boundary_values_within_tolerance_are_clipped():
    c = CpgParams.from_sequence([45.0 + 1e-12, math.pi + 1e-12, 0.0, 0.4, 0.0, 0.4, 0.5, 1.0])
    assert c.cpg_freq == 45.0 and c.phase_offset == math.pi
    assert c.as_tuple() == (45.0, math.pi, 0.0, 0.4, 0.0, 0.4, 0.5, 1.0)
    with pytest.raises(ValueError):
        CpgParams(
            cpg_freq=0.5,
            phase_offset=0.0,
            amp_vert=0.1,
            amp_horiz=0.1,
            offset_vert=0.1,
            offset_horiz=0.1,
            gain_left=1.0,
            gain_right=1.0,
        )


def _joint_commands(values, n_steps=60):
    """``(n_steps, 12)`` lift and swing targets sent to the motors, rad, after the warm-up."""
    cpg = Cpg(CpgParams.from_sequence(values))
    out = []
    for _ in range(n_steps):
        lift, swing, _ = stroke_to_angles(
            *cpg.motor_targets(), stroke_m=0.1, lift_max_rad=0.5, swing_max_rad=0.35
        )
        out.append(np.concatenate([lift, swing]))
        cpg.update()
    return np.array(out)


#: Controllers to probe around: the corner the optimizer found (amp_vert = 0, cpg_freq at its bound,
#: gains at their lower bound), a mid-box tripod, and the opposite corner.
PROBES = (
    (45.0, -1.938, 0.0, 0.254, 0.132, 0.0, 0.5, 0.5),
    (20.0, 1.0, 0.2, 0.2, 0.05, 0.05, 0.75, 0.75),
    (1.0, -math.pi, 0.4, 0.0, 0.4, 0.0, 1.0, 0.5),
)


@pytest.mark.parametrize("base", PROBES)
@pytest.mark.parametrize("index", range(len(CONTROLLER_PARAMS)))
def test_joint_commands_are_continuous_along_every_parameter(base, index):
    """A change of one parameter by d moves every joint command by O(d): shrinking d 100-fold shrinks the
    largest change about 100-fold. A switch (the source's ``amp_vert = 0`` case) would not shrink."""
    param = CONTROLLER_PARAMS[index]
    span = param.high - param.low
    ref = _joint_commands(base)
    changes = []
    for rel in (1e-6, 1e-8):
        moved = list(base)
        step = rel * span
        moved[index] = base[index] + step if base[index] + step <= param.high else base[index] - step
        changes.append(np.abs(_joint_commands(moved) - ref).max())
    assert changes[1] < 1e-3, (
        f"{param.name}: a {1e-8 * span:.1e} change moved a command by {changes[1]:.3g} rad"
    )
    assert changes[1] <= changes[0] / 20 + 1e-12, f"{param.name}: {changes}"
