"""Known answers of the external inputs (phev_ocp.models.inputs) of one step and of a preview
window: the expected values are written out here from the docstrings' conventions (speeds in
km/h / 3.6 / wheel radius, accel = (speed - speed_prev) / T_d, grade = atan(percent / 100))."""
from __future__ import annotations

import math

import numpy as np
import pytest

from phev_ocp.models import build_model
from phev_ocp.models.inputs import DeliveryCheck, ExternalInputs, ShiftMap, point_inputs

from conftest import MODEL_SCOPE


@pytest.fixture(scope=MODEL_SCOPE)
def bwd():
    return build_model("bwd")


def test_window_pads_with_the_last_step():
    v = np.arange(12.0).reshape(3, 4)
    z = np.zeros(4)
    inp = ExternalInputs(cycle_name="hand", v=v, time_s=np.arange(4.0), speed_mps=z, accel_mps2=z, grade_rad=z,
                         m_add_kg=z, demand_tau_w_nm=z, saturated=np.zeros(4, bool), speed_deficit_kmh=0.0,
                         distance_km=0.0)
    np.testing.assert_array_equal(inp.window(1, 2), [[1, 2], [5, 6], [9, 10]])
    np.testing.assert_array_equal(inp.window(2, 4), [[2, 3, 3, 3], [6, 7, 7, 7], [10, 11, 11, 11]])
    assert inp.window(0, 0).shape == (3, 0)


def test_point_inputs_known_answers(bwd):
    dt, rw = bwd.dt_s, bwd.params.vehicle.wheel_radius_m
    road = bwd.components.road_load

    def expect(tau, v_mps, v_prev_mps):
        return [tau, v_mps / rw, v_prev_mps / rw]

    # steady speed: both absent
    np.testing.assert_allclose(point_inputs(bwd, 36.0), expect(float(road(10.0, 0.0, 0.0, 0.0)), 10.0, 10.0),
                               rtol=1e-12)
    # the acceleration implies the previous speed
    np.testing.assert_allclose(point_inputs(bwd, 36.0, accel_mps2=0.5),
                               expect(float(road(10.0, 0.5, 0.0, 0.0)), 10.0, 10.0 - 0.5 * dt), rtol=1e-12)
    # the previous speed implies the acceleration
    np.testing.assert_allclose(point_inputs(bwd, 36.0, speed_prev_kmh=28.8),
                               expect(float(road(10.0, 2.0 / dt, 0.0, 0.0)), 10.0, 8.0), rtol=1e-12)
    # a 3 % grade
    np.testing.assert_allclose(point_inputs(bwd, 36.0, grade_pct=3.0),
                               expect(float(road(10.0, 0.0, math.atan(0.03), 0.0)), 10.0, 10.0), rtol=1e-12)
    assert point_inputs(bwd, 36.0, grade_pct=3.0)[0] > point_inputs(bwd, 36.0)[0] + 1000.0
    # a given wheel torque is taken as it is
    np.testing.assert_allclose(point_inputs(bwd, 36.0, accel_mps2=0.5, tau_w_nm=1234.0),
                               expect(1234.0, 10.0, 10.0 - 0.5 * dt), rtol=1e-12)


def test_delivery_check_of_one_step_is_the_batched_one(bwd):
    check = DeliveryCheck(bwd)
    w = 10.0 / bwd.params.vehicle.wheel_radius_m
    tau = [1000.0, 1e6, 3000.0]
    batch = check.many(tau, [w, w, w], [0.9 * w, w, 1.1 * w])
    assert batch.tolist()[:2] == [True, False]  # a small demand can be met, a huge one cannot
    assert [check(t, w, wp) for t, wp in zip(tau, [0.9 * w, w, 1.1 * w])] == batch.tolist()


def test_point_inputs_at_half_second_steps():
    """At T_d = 0.5 s the previous speed and the acceleration imply each other over half a second:
    0.5 m/s^2 from 36 km/h is 0.25 m/s less, 35.1 km/h; 36 km/h after 28.8 km/h is 2 m/s gained
    in 0.5 s, 4 m/s^2 (at T_d = 1 s a step multiplied or divided by T_d gives the same)."""
    m = build_model("bwd", dt_s=0.5)
    rw, road = m.params.vehicle.wheel_radius_m, m.components.road_load
    np.testing.assert_allclose(point_inputs(m, 36.0, accel_mps2=0.5),
                               [float(road(10.0, 0.5, 0.0, 0.0)), 10.0 / rw, 9.75 / rw], rtol=1e-12)
    np.testing.assert_allclose(point_inputs(m, 36.0, speed_prev_kmh=28.8),
                               [float(road(10.0, 4.0, 0.0, 0.0)), 10.0 / rw, 8.0 / rw], rtol=1e-12)


def test_shift_map_lookup_takes_the_nearest_node_clamped_to_the_grid():
    """A hand-made 3 x 3 map whose nine nodes hold nine different gears: the lookup returns the
    ratio of the gear at the nearest (speed, torque) node, and the edge node beyond the grid."""
    ratios = np.array([9.0, 8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0])
    gear = np.arange(1, 10).reshape(3, 3)  # gear[i, j] = 3 i + j + 1
    sm = ShiftMap(np.array([0.0, 10.0, 20.0]), np.array([-100.0, 0.0, 100.0]), gear, ratios)
    # speed nodes: below the grid, 0.4 and 0.6 of the first interval, the top node, beyond it
    omega = np.array([-5.0, 4.0, 6.0, 20.0, 50.0])
    i = np.array([0, 0, 1, 2, 2])
    for tau, j in ((-150.0, 0), (-60.0, 0), (-40.0, 1), (30.0, 1), (70.0, 2), (500.0, 2)):
        np.testing.assert_array_equal(sm.lookup(omega, np.full(5, tau)), ratios[3 * i + j])
    assert float(sm.lookup(16.0, 100.0)) == ratios[gear[2, 2] - 1] == 1.0
