"""Known answers of the external inputs (phev_ocp.models.inputs) of one step and of a preview
window: the expected values are written out here from the docstrings' conventions (speeds in
km/h / 3.6 / wheel radius, accel = (speed - speed_prev) / T_d, grade = atan(percent / 100))."""
from __future__ import annotations

import math

import numpy as np
import pytest

from phev_ocp.models import build_model
from phev_ocp.models.inputs import DeliveryCheck, ExternalInputs, point_inputs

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
