"""Known answers of the mode enumerator (phev_ocp.models.modes) beyond test_models.py's screen
test: the screen's outputs are the model's at the SoC and parameters asked for, and candidate
gears are integers (they index per-gear arrays)."""
from __future__ import annotations

import numpy as np
import pytest

from phev_ocp.models import build_model
from phev_ocp.models.modes import candidates, screen_modes

from conftest import MODEL_SCOPE


@pytest.fixture(scope=MODEL_SCOPE)
def bwd():
    return build_model("bwd")


V = np.array([[500.0, 800.0], [15.0, 10.0], [15.0, 9.5]])  # wheel torque [N m], speed, previous speed [rad/s]


def test_screen_outputs_are_the_model_at_the_soc_and_parameters_asked_for(bwd):
    enc = bwd.encoder
    aux = float(bwd.default_p()[0]) + 1000.0
    s = screen_modes(bwd, V, p=[aux], soc=0.6)
    base = screen_modes(bwd, V)  # at the bottom of the battery window, default parameters
    for en, g, k in ((0, 8, 0), (1, 10, 1), (0, 12, 1)):
        ref = bwd.evaluate(enc.x(0.6, en, g), enc.u(0.0, en, g), V[:, k], [aux])
        for name in ("battery_current_a", "p_batt_w", "fuel_kg"):
            assert s.outputs[name][en, g - 1, k] == pytest.approx(float(np.ravel(ref[name])[0]), rel=1e-12), name
        # the auxiliary load adds to the battery power one for one
        assert s.outputs["p_batt_w"][en, g - 1, k] - base.outputs["p_batt_w"][en, g - 1, k] == pytest.approx(1000.0, rel=1e-9)
        ref0 = bwd.evaluate(enc.x(bwd.params.battery.soc_min_fraction, en, g), enc.u(0.0, en, g), V[:, k])
        assert base.outputs["battery_current_a"][en, g - 1, k] == pytest.approx(
            float(np.ravel(ref0["battery_current_a"])[0]), rel=1e-12)
    # the SoC moves the current (OCV), not which modes can run
    assert not np.allclose(s.outputs["battery_current_a"], base.outputs["battery_current_a"])
    np.testing.assert_array_equal(s.speed_ok, base.speed_ok)


def test_candidate_gears_are_integers(bwd):
    s = screen_modes(bwd, np.array([[500.0, 0.0], [15.0, 1e4], [15.0, 1e4]]))
    for k in (0, 1):  # a step with modes, and one that no gear serves (every gear, engine off)
        c = candidates(s, k, 3)
        assert c.gear.dtype.kind == "i" and c.size > 0
        np.testing.assert_array_equal(np.arange(13)[c.gear], c.gear)


def test_engine_on_up_to_the_engine_maximum_speed(bwd):
    """Just below the engine's maximum speed the full-load torque is small but positive (the
    curve falls linearly to 0 N m at its last node, the maximum speed): the engine can run there,
    and its candidates take fractions of that torque.  Worked out in the direct gear (h = 1)."""
    from phev_ocp.models.components import RPM
    from phev_ocp.params import load_params

    P = load_params()
    x, y = np.asarray(P.engine.full_load_torque_nm.x, float), np.asarray(P.engine.full_load_torque_nm.y, float)
    assert x[-1] == P.engine.max_speed_rpm and y[-1] == 0.0
    n_e = P.engine.max_speed_rpm - 0.1  # rpm
    t_full = y[-1] + (y[-2] - y[-1]) * (x[-1] - n_e) / (x[-1] - x[-2])  # about 0.57 N m
    top = P.gearbox.gear_ratios.index(1.0) + 1
    omega_w = n_e * RPM / P.vehicle.final_drive_ratio
    s = screen_modes(bwd, np.array([[0.0], [omega_w], [omega_w]]))
    assert top in s.engine_on_gears(0).tolist()
    assert s.engine_max_torque_nm[top - 1, 0] == pytest.approx(t_full, rel=1e-9)
    c = candidates(s, 0, 3)
    sel = (c.engine_on == 1) & (c.gear == top)
    np.testing.assert_allclose(c.tau_eR_nm[sel], [0.0, 0.5 * t_full, t_full], rtol=1e-9)


def test_ext_screen_holds_the_previous_mode_equal_to_the_mode():
    """EXT-BWD's screen: the previous mode is the mode itself, so no transient is charged and the
    outputs are the model's at x = (soc, engine_on, gear)."""
    ext = build_model("ext-bwd")
    enc = ext.encoder
    s = screen_modes(ext, V, soc=0.6)
    for en, g, k in ((0, 8, 0), (1, 10, 1)):
        ref = ext.evaluate(enc.x(0.6, en, g), enc.u(0.0, en, g), V[:, k])
        for name in ("p_batt_w", "battery_current_a", "fuel_kg"):
            assert s.outputs[name][en, g - 1, k] == pytest.approx(float(np.ravel(ref[name])[0]), rel=1e-12), name
        for name in ("engine_start", "gear_shift", "e_e_on_j", "p_dyn_loss_w"):
            assert s.outputs[name][en, g - 1, k] == 0.0, name


def test_candidates_are_the_screens_gears_also_when_both_lists_have_one_length():
    """Engine off in exactly the gears the screen passes, engine on at the torque fractions of
    the full load in its engine-on gears; every gear comes back only when no mode passes.  A
    hand-made screen with as many engine-off as engine-on gears (2 and 2)."""
    from types import SimpleNamespace

    from phev_ocp.models.modes import torque_fractions

    tmax = np.tile(np.arange(1.0, 13.0)[:, None] * 100.0, (1, 2))  # gear g: 100 g N m, two steps
    lists = {0: ([2, 3], [5, 6]), 1: ([], [])}
    screen = SimpleNamespace(n_gears=12, engine_max_torque_nm=tmax,
                             engine_off_gears=lambda k: np.asarray(lists[k][0], np.int64),
                             engine_on_gears=lambda k: np.asarray(lists[k][1], np.int64))
    fr = torque_fractions(3)
    c = candidates(screen, 0, 3)
    np.testing.assert_array_equal(c.gear[c.engine_on == 0], [2, 3])
    np.testing.assert_array_equal(c.gear[c.engine_on == 1], np.repeat([5, 6], fr.size))
    np.testing.assert_allclose(c.tau_eR_nm[c.engine_on == 1], np.concatenate([500.0 * fr, 600.0 * fr]))
    np.testing.assert_array_equal(c.tau_eR_nm[c.engine_on == 0], 0.0)
    none = candidates(screen, 1, 3)
    np.testing.assert_array_equal(none.gear, np.arange(1, 13))
    assert not none.engine_on.any()
    assert candidates(screen, 1, 3, all_gears_if_none=False).size == 0
