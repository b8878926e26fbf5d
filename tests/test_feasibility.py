"""The closed loop never leaves the plant's bounds: controllers check their actions on the plant's
model, look ahead for surges, and where nothing delivers the demand the plant cuts the traction
torque (plants/saturation.py) and the Result records the saturated step and the speed lag."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import builtin_cycle_head

from phev_ocp.closed_loop import simulate
from phev_ocp.controllers.ecms import RbEcms, RbEcmsExt, controller_model
from phev_ocp.models.inputs import external_inputs
from phev_ocp.params import load_params
from phev_ocp.plants.backward import BackwardPlant
from phev_ocp.plants.base import Action, State
from phev_ocp.plants.saturation import delivery_ok

SURGE = 87  # HDUDDS: a 14.4 kN m wheel-torque surge right after electric drive in gear 11


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    params = load_params()
    model = controller_model("ext-bwd", params)
    cyc = builtin_cycle_head(tmp_path_factory, "hdudds", 100)
    return params, model, external_inputs(model, cyc)


def test_the_surge_is_left_alone_without_anticipation_and_the_plant_cuts_it(head):
    """Without a preview the surge step cannot be served from electric drive in the gear eq. 9
    held (r_c of a start with a shift): the plant delivers what it can, the step is saturated
    and the lag recorded, every margin holds and the run is ok."""
    params, model, inputs = head
    ctrl = RbEcmsExt(params=params, options={"anticipation_steps": 0}, model=model)
    r = simulate(ctrl, BackwardPlant(model, inputs), State(0.30, 0, 1))
    cut = {d["step"]: d for d in r.metadata["plant_saturated_steps"]}
    assert SURGE in cut and cut[SURGE]["torque_deficit_nm"] > 1000 and cut[SURGE]["speed_lag_kmh"] > 0.5
    assert r.status == "ok" and r.summary["n_violating_steps"] == 0
    assert r.summary["speed_deficit_kmh"] == pytest.approx(max(d["speed_lag_kmh"] for d in cut.values()))
    assert r.trajectory["wheel_torque_nm"][SURGE] == pytest.approx(inputs.v[0, SURGE] - cut[SURGE]["torque_deficit_nm"])
    assert r.metadata["modes"]["saturate"] >= 1


def test_the_preview_holds_the_gear_the_start_needs(head):
    params, model, inputs = head
    ctrl = RbEcmsExt(params=params, model=model)  # anticipation_steps: 2 by default
    r = simulate(ctrl, BackwardPlant(model, inputs), State(0.30, 0, 1))
    assert r.status == "ok" and r.summary["n_violating_steps"] == 0
    assert SURGE not in {d["step"] for d in r.metadata["plant_saturated_steps"]}
    assert r.trajectory["engine_on"][SURGE] == 1


def test_a_bwd_planner_checks_its_action_on_the_ext_bwd_plant(head):
    """RB+ECMS plans on BWD (no r_c); on the EXT-BWD plant it used to leave the bounds in this
    head (step 98 and the surge); it now applies only actions the plant's model accepts."""
    params, model, inputs = head
    r = simulate(RbEcms(params=params, options={"anticipation_steps": 0}), BackwardPlant(model, inputs),
                 State(0.30, 0, 1))
    assert r.status == "ok" and r.summary["n_violating_steps"] == 0


def test_the_plant_cut_keeps_every_delivery_bound(head):
    """An action that cannot deliver the surge (electric drive in gear 11) is cut to the largest
    fraction that keeps the bounds, to 1/1000 of the demand."""
    params, model, inputs = head
    plant = BackwardPlant(model, inputs)
    rep = plant.advance(State(0.30, 0, 11), Action(0.0, 0, 8), SURGE)
    assert rep.values["saturated"] and delivery_ok(rep.margins, 1e-6)[0]
    assert 0 < rep.values["torque_deficit_nm"] < inputs.v[0, SURGE]
    # 0.1 % more torque than delivered breaks a bound
    more = rep.values["wheel_torque_nm"] + 2e-3 * inputs.v[0, SURGE]
    x, u = plant._pack.x(State(0.30, 0, 11)), plant._pack.u(Action(0.0, 0, 8))
    u[model.encoder.u_rows["brake_w_nm"].start] = more - inputs.v[0, SURGE]
    m = np.asarray(plant._flat(x, u, inputs.v[:, SURGE], plant.p)).ravel()[plant._margin_rows]
    assert not delivery_ok(m, 1e-6)[0]


def test_a_cut_run_equals_the_replay_of_its_controls_with_the_brake_row(head):
    """The cut is the model's own brake control: replaying the applied controls with the cut in
    U's brake row reproduces the closed loop's log (fuel, SoC, wheel torque, deficit)."""
    from phev_ocp.results import controls_matrix, result_from_controls

    params, model, inputs = head
    start = State(0.30, 0, 1)
    r = simulate(RbEcmsExt(params=params, options={"anticipation_steps": 0}, model=model),
                 BackwardPlant(model, inputs), start)
    t = r.trajectory
    U = controls_matrix(model, t["engine_torque_ref_nm"], t["engine_on"], t["gear"])
    for d in r.metadata["plant_saturated_steps"]:
        U[model.encoder.u_rows["brake_w_nm"].start, d["step"]] = -d["torque_deficit_nm"]
    again = result_from_controls(model, inputs, model.encoder.x_of(start), U, method=r.method, cycle=r.cycle)
    for col in ("soc", "fuel_g", "mg_torque_nm", "wheel_torque_nm", "battery_power_kw"):
        np.testing.assert_allclose(t[col], again.trajectory[col], rtol=1e-9, atol=1e-9, err_msg=col)
    for key in ("fuel_l", "soc_final", "n_saturated_steps", "n_plant_saturated_steps", "speed_deficit_kmh"):
        assert r.summary[key] == pytest.approx(again.summary[key], rel=1e-9), key
    assert again.status == "ok" and again.metadata["violated_bounds"] == []
