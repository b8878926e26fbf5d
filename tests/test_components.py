"""Known answers of the CasADi building blocks of the powertrain (phev_ocp.models.components):
the tables' clamps (hard in the model, each end rounded by width * ln 2 with ``kink_width`` > 0,
width = kink_width times the shortest step of that axis), the default linear interpolation of a
curve, and eq. 3's input-shaft torque near standstill.  Expected values are written from the raw
parameter tables."""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from phev_ocp.models.components import RPM, Components, _clamped_curve
from phev_ocp.params import load_params

P = load_params()
LN2 = math.log(2.0)


def _values(f, xs):
    return np.array([float(f(x)) for x in xs])


def test_curves_are_linear_through_their_nodes_and_held_beyond_their_tables():
    # the model's full-load curve (kink_width 0) and the forward plant's turbo lag, which
    # models/forward.py builds with _clamped_curve's default
    for curve, f in ((P.engine.full_load_torque_nm, Components(P).engine_max_torque),
                     (P.engine.turbo_time_constant_s, _clamped_curve("lag", P.engine.turbo_time_constant_s, "w", "t"))):
        x, y = np.asarray(curve.x, float), np.asarray(curve.y, float)
        np.testing.assert_allclose(_values(f, x * RPM), y, rtol=0, atol=1e-12)
        mid = 0.5 * (x[1:] + x[:-1])
        np.testing.assert_allclose(_values(f, mid * RPM), 0.5 * (y[1:] + y[:-1]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(_values(f, [0.5 * x[0] * RPM, 2.0 * x[-1] * RPM]), [y[0], y[-1]], rtol=0, atol=1e-12)


def test_rounded_clamps_move_each_table_end_by_width_ln2():
    k = 0.01
    smooth = Components(P, kink_width=k)
    # the 2-D maps' arguments: speed (table in rpm, argument in rad/s) and torque
    for m in smooth.maps.values():
        gx, gy = np.asarray(m.grid.x, float), np.asarray(m.grid.y, float)
        wx, wy = k * np.min(np.diff(gx)) * RPM, k * np.min(np.diff(gy))
        w, t = ca.SX.sym("w"), ca.SX.sym("t")
        f = ca.Function("a", [w, t], [m.arguments(w, t)])
        lo = np.asarray(f(gx[0] * RPM, gy[0])).ravel()
        hi = np.asarray(f(gx[-1] * RPM, gy[-1])).ravel()
        np.testing.assert_allclose(lo, [gx[0] * RPM + wx * LN2, gy[0] + wy * LN2], rtol=1e-12)
        np.testing.assert_allclose(hi, [gx[-1] * RPM - wx * LN2, gy[-1] - wy * LN2], rtol=1e-12)
        inside = np.asarray(f(0.5 * (gx[0] + gx[-1]) * RPM, 0.5 * (gy[0] + gy[-1]))).ravel()
        np.testing.assert_allclose(inside, [0.5 * (gx[0] + gx[-1]) * RPM, 0.5 * (gy[0] + gy[-1])], rtol=1e-12)
    # a 1-D curve's speed clamp: the curve is read width * ln 2 inside each end of its table
    # (its nearest interior corner is >= 100 widths away there, so the curve is its end segment)
    for curve, name in ((P.engine.full_load_torque_nm, "engine_max_torque"), (P.engine.drag_torque_nm, "engine_drag_torque")):
        x, y = np.asarray(curve.x, float), np.asarray(curve.y, float)
        wc = k * np.min(np.diff(x)) * RPM
        s0, s1 = (y[1] - y[0]) / ((x[1] - x[0]) * RPM), (y[-1] - y[-2]) / ((x[-1] - x[-2]) * RPM)
        f = getattr(smooth, name)
        assert float(f(x[0] * RPM)) == pytest.approx(y[0] + s0 * wc * LN2, rel=1e-9), name
        assert float(f(x[-1] * RPM)) == pytest.approx(y[-1] - s1 * wc * LN2, rel=1e-9), name
    # the battery's SoC clamp (no unit scale): OCV at the bottom of its table
    b = P.battery
    x, y = np.asarray(b.cell_ocv_v.x, float), np.asarray(b.cell_ocv_v.y, float)
    ws = k * np.min(np.diff(x))
    u_oc = float(smooth.battery(x[0], 0.0)[1])
    assert u_oc == pytest.approx(b.cells_in_series_count * (y[0] + (y[1] - y[0]) / (x[1] - x[0]) * ws * LN2), rel=1e-9)


def test_eq3_input_shaft_torque_near_standstill():
    """eq. 3 per gear: (tau_w / eta (traction) or tau_w * eta (braking) + spin losses at the wheel)
    / (i_o h); spin losses io h (T_0 + T_1 n_in) + io T_fd while the wheels turn, none at standstill."""
    comp = Components(P)
    io, h = P.vehicle.final_drive_ratio, np.asarray(P.gearbox.gear_ratios, float)
    eta = np.where(h == 1.0, P.gearbox.efficiency_direct_eff, P.gearbox.efficiency_indirect_eff) * P.final_drive.efficiency_eff
    tw, ww = ca.SX.sym("tau_w"), ca.SX.sym("omega_w")
    f = ca.Function("tis", [tw, ww], [comp.input_shaft_torque(tw, ww)])

    def spin(omega_w):
        n_in = io * omega_w / RPM * h
        return io * h * (P.gearbox.spin_loss_torque_nm + P.gearbox.spin_loss_torque_per_rpm_nm * n_in) \
            + io * P.final_drive.drag_torque_nm

    for tau_w, omega_w, expected in ((1000.0, 0.0, 1000.0 / eta),            # standstill: no spin loss
                                     (1000.0, 0.5, 1000.0 / eta + spin(0.5)),  # creeping: spin losses
                                     (0.5, 20.0, 0.5 / eta + spin(20.0)),      # a small traction torque
                                     (-800.0, 20.0, -800.0 * eta + spin(20.0))):  # braking
        got = np.asarray(f(tau_w, omega_w)).ravel()
        np.testing.assert_allclose(got, expected / (io * h), rtol=1e-12, err_msg=f"{tau_w} N m at {omega_w} rad/s")


@pytest.mark.parametrize("x, y", [((0.0, 1.0, 3.0), (0.0, 2.0, 1.0)),              # the fewest nodes with a corner
                                  ((0.0, 1.0, 3.0, 4.0, 6.0), (0.0, 2.0, 1.0, 3.0, 3.0))])
def test_rounded_curves_move_every_interior_corner_by_slope_change_width_ln2(x, y):
    """A 1-D table through _interp1 with kink_width k: at each interior node the curve lies
    |slope change| * width * ln 2 off the table (width = k times the shortest step), the other
    corners being >= 1 / k widths away; far from the corners it is the table."""
    from phev_ocp.models.components import _interp1
    from phev_ocp.params import Curve

    k = 0.01
    xa, ya = np.asarray(x), np.asarray(y)
    f = _interp1("c", Curve(xa, ya), kink_width=k)
    width = k * np.min(np.diff(xa))
    slopes = np.diff(ya) / np.diff(xa)
    for i in range(1, xa.size - 1):
        assert float(f(xa[i])) == pytest.approx(ya[i] + (slopes[i] - slopes[i - 1]) * width * LN2, rel=1e-12), i
    np.testing.assert_allclose(_values(f, 0.5 * (xa[1:] + xa[:-1])), 0.5 * (ya[1:] + ya[:-1]), rtol=0, atol=1e-12)
