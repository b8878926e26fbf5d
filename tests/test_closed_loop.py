"""The closed loop: the Result comes from the plant's log, which for a backward plant equals the
open-loop re-simulation of the same controls; previews, resets and control intervals."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import builtin_cycle_head

from phev_ocp.closed_loop import simulate, simulate_strategy
from phev_ocp.controllers.base import Action, Preview
from phev_ocp.controllers.ecms import RbEcms, RbEcmsExt
from phev_ocp.errors import InputError
from phev_ocp.models import build_model
from phev_ocp.models.inputs import external_inputs
from phev_ocp.plants.backward import BackwardPlant
from phev_ocp.plants.base import State
from phev_ocp.results import TRAJECTORY_COLUMNS, controls_matrix, result_from_controls


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    return builtin_cycle_head(tmp_path_factory, "manhattan", 300)


class Recorder:
    """Replays scripted actions and records what it is shown."""

    name = "recorder"

    def __init__(self, actions, horizon=1, dt_s=1.0):
        self.actions, self.horizon, self.dt_s = actions, horizon, dt_s
        self.resets, self.seen = [], []

    def reset(self, initial_state):
        self.resets.append(initial_state)
        self.seen = []

    def step(self, state, preview):
        self.seen.append((state, preview))
        return self.actions[preview.k]


@pytest.mark.parametrize("kind,ctrl_cls,start", [
    ("ext-bwd", RbEcmsExt, State(0.30, 0, 1)),
    ("ext-bwd", RbEcms, State(0.30, 1, 5)),   # engine on and 5th gear before step 0
    ("bwd", RbEcms, State(0.29, 0, 1)),
])
def test_closed_loop_log_equals_the_open_loop_rollout(cycle, kind, ctrl_cls, start):
    """Every trajectory column and summary figure of the closed loop equals the re-simulation of
    its controls through ``result_from_controls`` (the DP/NLP path) to 1e-9."""
    m = build_model(kind)
    inputs = external_inputs(m, cycle)
    ctrl = ctrl_cls(options={"soc_reference": 0.30}, model=m if ctrl_cls.model_kind == kind else None)
    loop = simulate(ctrl, BackwardPlant(m, inputs), start)
    t = loop.trajectory
    assert loop.summary["n_gear_shifts"] > 3 and loop.summary["n_engine_on"] > 0
    U = controls_matrix(m, t["engine_torque_ref_nm"], t["engine_on"], t["gear"])
    again = result_from_controls(m, inputs, m.encoder.x_of(start), U, method=loop.method, cycle=loop.cycle,
                                 soc_target=loop.summary.get("soc_target"))
    assert list(t) == list(TRAJECTORY_COLUMNS) == list(again.trajectory)
    for col in TRAJECTORY_COLUMNS:
        np.testing.assert_allclose(t[col], again.trajectory[col], rtol=1e-9, atol=1e-9, err_msg=col)
    np.testing.assert_array_equal(t["gear"], again.trajectory["gear"])
    for key, val in again.summary.items():
        assert loop.summary[key] == pytest.approx(val, rel=1e-9, abs=1e-9), key
    # no step was cut by the plant here (a cut step's brake control is not in U)
    assert "n_plant_saturated_steps" not in loop.summary
    assert set(loop.summary) - set(again.summary) == {"n_violating_steps"}
    assert (loop.status, loop.metadata["violated_bounds"]) == (again.status, again.metadata["violated_bounds"])


def test_counts_start_from_the_initial_mode_where_the_plant_holds_it(cycle):
    """EXT-BWD counts a start/shift into step 0 from the initial state; BWD has no previous mode."""
    acts = [Action(0.0, 1, 3)] + [Action(0.0, 0, 3)] * (cycle.time_s.size - 2)
    counts = {}
    for kind in ("ext-bwd", "bwd"):
        m = build_model(kind)
        r = simulate(Recorder(acts), BackwardPlant(m, external_inputs(m, cycle)), State(0.3, 0, 1))
        counts[kind] = (r.summary["n_engine_on"], r.summary["n_gear_shifts"])
    assert counts == {"ext-bwd": (1, 1), "bwd": (1, 0)}


def test_controller_is_reset_and_sees_a_padded_preview(cycle):
    m = build_model("bwd")
    inputs = external_inputs(m, cycle)
    n = inputs.n_steps
    ctrl = Recorder([Action(0.0, 0, 4)] * n, horizon=5)
    r = simulate(ctrl, BackwardPlant(m, inputs), State(0.3, 1, 2))
    assert ctrl.resets == [State(0.3, 1, 2)] and len(ctrl.seen) == n
    state0, pv0 = ctrl.seen[0]
    assert state0 == State(0.3, 1, 2)
    for k in (0, 17, n - 3, n - 1):
        state, pv = ctrl.seen[k]
        assert isinstance(pv, Preview) and (pv.k, pv.time_s) == (k, inputs.time_s[k])
        assert pv.v.shape == (3, 5)
        np.testing.assert_array_equal(pv.v, inputs.window(k, 5))
        np.testing.assert_array_equal(pv.current, inputs.v[:, k])
    np.testing.assert_array_equal(ctrl.seen[-1][1].v, np.repeat(inputs.v[:, -1:], 5, axis=1))
    # the state a controller sees is the plant's report of the step before
    assert ctrl.seen[5][0].soc == pytest.approx(r.trajectory["soc"][5], abs=0)
    assert ctrl.seen[5][0].gear_prev == 4
    # a second run starts afresh
    simulate(ctrl, BackwardPlant(m, inputs), State(0.31))
    assert ctrl.resets[-1] == State(0.31) and len(ctrl.seen) == n


def test_the_control_intervals_must_agree(cycle):
    m = build_model("bwd")
    plant = BackwardPlant(m, external_inputs(m, cycle))
    with pytest.raises(InputError, match="time step"):
        simulate(Recorder([], dt_s=0.5), plant, State(0.3))


def test_simulate_strategy_rejects_bad_input():
    with pytest.raises(InputError, match="strategy"):
        simulate_strategy("nope")
    with pytest.raises(InputError, match="soc_initial"):
        simulate_strategy("rb-ecms", soc_initial=1.2)
    with pytest.raises(InputError, match="gear_initial"):
        simulate_strategy("rb-ecms", cycle="manhattan", sets={"gear_initial": 13})
