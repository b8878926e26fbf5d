"""Known answers of the encoder of states, controls and modes (phev_ocp.models.encoding) and of
the signature's positions (phev_ocp.models.signature), on a three-gear encoder: every expected
column below is written out by hand from the conventions of the encoding module."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from phev_ocp.models.encoding import Encoder, State
from phev_ocp.models.signature import make_signature

EXT = Encoder(n_gears=3, extended=True)
BWD = Encoder(n_gears=3, extended=False)


def _numeric(fn_inputs, expr, values):
    return np.asarray(ca.Function("f", fn_inputs, [expr])(*values)).ravel()


def test_symbolic_columns_are_the_numeric_ones():
    soc, en, tau, brake = (ca.SX.sym(n) for n in ("soc", "en", "tau", "brake"))
    gw = ca.SX.sym("gw", 3)
    x = EXT.x_symbolic(soc, en, gw)
    assert x.shape == (5, 1)
    got = _numeric([soc, en, gw], x, [0.31, 1.0, [0.0, 1.0, 0.0]])
    np.testing.assert_array_equal(got, [0.31, 1.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(got, EXT.x(0.31, 1, 2))
    # BWD's x is the SoC alone
    assert BWD.x_symbolic(soc, en, gw).shape == (1, 1)
    u = EXT.u_symbolic(tau, en, gw, brake)
    assert u.shape == (6, 1)
    got = _numeric([tau, en, gw, brake], u, [150.0, 1.0, [0.0, 0.0, 1.0], 40.0])
    np.testing.assert_array_equal(got, [150.0, 1.0, 0.0, 0.0, 1.0, 40.0])
    np.testing.assert_array_equal(got, EXT.u(150.0, 1, 3, 40.0))


def test_u_relaxed_known_columns():
    U = EXT.u_relaxed([100.0, 200.0], [1.0, 0.5], [[0.5, 0.0], [0.5, 0.25], [0.0, 0.75]], 30.0)
    np.testing.assert_array_equal(U, [[100.0, 200.0],   # tau_eR_nm
                                      [1.0, 0.5],       # engine_on
                                      [0.5, 0.0], [0.5, 0.25], [0.0, 0.75],  # gear weights
                                      [30.0, 30.0]])    # brake_w_nm, broadcast
    # one-hot weights (here integers) give the column of the 1-based gear
    np.testing.assert_array_equal(EXT.u_relaxed(150.0, 1, [0, 1, 0])[:, 0], EXT.u(150.0, 1, 2))
    np.testing.assert_array_equal(EXT.decode_u(U)["gear"], [1, 3])


def test_x_mode_is_the_previous_mode():
    # mode = engine_on * n_gears + gear - 1
    X = EXT.x([0.3, 0.3, 0.3], [0, 1, 1], [1, 2, 3])
    np.testing.assert_array_equal(EXT.x_mode(X), [0, 4, 5])
    assert int(EXT.x_mode(EXT.x(0.3, 1, 3))) == 5
    assert EXT.mode_parts(EXT.x_mode(X))[1].tolist() == [1, 2, 3]


@pytest.mark.parametrize("extended", [False, True])
def test_signature_positions_are_the_encoder_rows(extended):
    sig, enc = make_signature(extended, 3), Encoder(n_gears=3, extended=extended)
    assert sig.index("x", "soc") == enc.x_rows["soc"].start == 0
    if extended:
        assert sig.index("x", "engine_on_prev") == enc.x_rows["engine_on_prev"].start == 1
        assert [sig.index("x", f"gear_prev_{j}") for j in (1, 2, 3)] == list(range(2, 5))
    r = enc.u_rows
    assert sig.index("u", "tau_eR_nm") == r["tau_eR_nm"].start == 0
    assert sig.index("u", "engine_on") == r["engine_on"].start == 1
    assert [sig.index("u", f"gear_{j}") for j in (1, 2, 3)] == list(range(r["gear"].start, r["gear"].stop)) == [2, 3, 4]
    assert sig.index("u", "brake_w_nm") == r["brake_w_nm"].start == 5
    assert [sig.index("v", n) for n in ("tau_w_nm", "omega_w_radps", "omega_w_prev_radps")] == [0, 1, 2]
    assert sig.index("p", "aux_power_w") == 0
    with pytest.raises(ValueError):
        sig.index("u", "soc")


def test_u_symbolic_brake_defaults_to_zero():
    # docs/models.md: brake_w_nm is 0 unless a caller sets it, symbolic columns as numeric ones
    tau, en = ca.SX.sym("tau"), ca.SX.sym("en")
    gw = ca.SX.sym("gw", 3)
    got = _numeric([tau, en, gw], EXT.u_symbolic(tau, en, gw), [150.0, 1.0, [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(got, [150.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(got, EXT.u(150.0, 1, 3))


def test_mode_numbers_are_integers_also_of_float_columns():
    # mode = engine_on * n_gears + gear - 1 on three gears; the inputs as a trajectory gives them
    # (engine status a float column; every column a float once read back from trajectory.csv)
    for en, g in (([0.0, 1.0, 1.0], [3, 2, 1]), ([0.0, 1.0, 1.0], [3.0, 2.0, 1.0])):
        modes = EXT.mode(np.array(en), np.array(g))
        assert modes.dtype.kind == "i"
        np.testing.assert_array_equal(modes, [2, 4, 3])
        # mode numbers index per-mode arrays (the DP's discrete states)
        np.testing.assert_array_equal(np.arange(10, 16)[modes], [12, 14, 13])
    assert EXT.mode(1.0, 3.0) == 5 and np.asarray(EXT.mode(1.0, 3.0)).dtype.kind == "i"


def test_mode_parts_known_answers_also_of_float_mode_numbers():
    # mode d = engine_on * n_gears + gear - 1 on three gears: engine_on = d // 3, gear = d % 3 + 1
    for modes in (np.arange(6), np.arange(6.0)):
        en, g = EXT.mode_parts(modes)
        assert en.dtype.kind == "i" and g.dtype.kind == "i"
        np.testing.assert_array_equal(en, [0, 0, 0, 1, 1, 1])
        np.testing.assert_array_equal(g, [1, 2, 3, 1, 2, 3])


def test_x_defaults_are_engine_off_in_gear_1():
    # the previous mode of a State() by default: engine off, gear 1
    np.testing.assert_array_equal(EXT.x(0.3), [0.3, 0.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(EXT.x_of(State(0.3)), [0.3, 0.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(BWD.x(0.3), [0.3])


def test_x_columns_broadcast_a_scalar_soc_against_arrays():
    # one column per point whichever argument is the array
    np.testing.assert_array_equal(EXT.x(0.3, [0, 1], 2), [[0.3, 0.3], [0.0, 1.0], [0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    np.testing.assert_array_equal(EXT.x(0.3, 1, [1, 3]), [[0.3, 0.3], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    np.testing.assert_array_equal(EXT.u(150.0, [0, 1], 2), [[150.0, 150.0], [0.0, 1.0], [0.0, 0.0], [1.0, 1.0],
                                                            [0.0, 0.0], [0.0, 0.0]])


def test_gears_out_of_range_are_refused_by_range():
    for g in (0, 4):
        with pytest.raises(ValueError, match=r"gear numbers must be 1\.\.3, got "):
            EXT.u(100.0, 1, g)
        with pytest.raises(ValueError, match=rf"gear numbers must be 1\.\.3, got {g}\.\.{g}"):
            EXT.x(0.3, 0, g)
    with pytest.raises(ValueError, match=r"got 0\.\.4"):
        EXT.u(100.0, 1, [0, 2, 4])


def test_decode_one_column_gives_scalars_and_the_weights():
    d = EXT.decode_u(EXT.u(150.0, 1, 2, 40.0))
    assert (d["tau_eR_nm"], d["engine_on"], d["gear"], d["brake_w_nm"]) == (150.0, 1.0, 2, 40.0)
    np.testing.assert_array_equal(d["gear_weights"], [0.0, 1.0, 0.0])
    d = EXT.decode_u(EXT.u([150.0, 0.0], [1, 0], [2, 3], [40.0, 0.0]))
    np.testing.assert_array_equal(d["gear_weights"], [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_array_equal(d["brake_w_nm"], [40.0, 0.0])
    np.testing.assert_array_equal(d["tau_eR_nm"], [150.0, 0.0])
    d = EXT.decode_x(EXT.x(0.31, 1, 3))
    assert (d["soc"], d["engine_on_prev"], d["gear_prev"]) == (0.31, 1, 3)
    d = EXT.decode_x(EXT.x([0.31, 0.42], [1, 0], [3, 1]))
    np.testing.assert_array_equal(d["soc"], [0.31, 0.42])
    np.testing.assert_array_equal(d["engine_on_prev"], [1, 0])
    np.testing.assert_array_equal(d["gear_prev"], [3, 1])
    assert d["engine_on_prev"].dtype.kind == "i" and d["gear_prev"].dtype.kind == "i"
    assert EXT.state_of(EXT.x(0.31, 1, 3)) == State(0.31, 1, 3)


def test_bwd_decodes_an_unknown_previous_mode():
    # BWD's x is the SoC alone: engine_on_prev = 0 and gear_prev = 0 (unknown), a State in gear 1
    d = BWD.decode_x(BWD.x([0.31, 0.42]))
    np.testing.assert_array_equal(d["soc"], [0.31, 0.42])
    for key in ("engine_on_prev", "gear_prev"):
        assert d[key].dtype.kind == "i"
        np.testing.assert_array_equal(d[key], [0, 0])
    d = BWD.decode_x(BWD.x(0.31))
    assert (d["soc"], d["engine_on_prev"], d["gear_prev"]) == (0.31, 0, 0)
    assert BWD.state_of(BWD.x(0.31)) == State(0.31, 0, 1)
