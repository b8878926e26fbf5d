"""Known answers of the encoder of states, controls and modes (phev_ocp.models.encoding) and of
the signature's positions (phev_ocp.models.signature), on a three-gear encoder: every expected
column below is written out by hand from the conventions of the encoding module."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from phev_ocp.models.encoding import Encoder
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
