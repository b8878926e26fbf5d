"""The plant protocol and the backward plant: what it reports per step, that it records a
violated bound, that its batched replay equals stepping, and the log."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import builtin_cycle_head

from phev_ocp.errors import InputError
from phev_ocp.models import build_model
from phev_ocp.models.inputs import external_inputs
from phev_ocp.models.signature import MARGIN_NAMES, OUTPUT_NAMES
from phev_ocp.plants.backward import BackwardPlant
from phev_ocp.plants.base import REPORTED_NAMES, Action, Plant, PlantLog, State


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    return builtin_cycle_head(tmp_path_factory, "manhattan", 120)


@pytest.fixture(scope="module", params=["bwd", "ext-bwd"])
def plant(request, short_cycle):
    m = build_model(request.param)
    return BackwardPlant(m, external_inputs(m, short_cycle))


def _script(n, seed=0):
    """A mixed control sequence: electric drive, engine on at part load, shifts."""
    rng = np.random.default_rng(seed)
    en = (rng.random(n) < 0.4).astype(int)
    gear = np.clip(np.cumsum(rng.integers(-1, 2, n)) + 4, 1, 12)
    tau = en * rng.uniform(0.0, 400.0, n)
    return tau, en, gear


def test_backward_plant_implements_the_protocol(plant):
    assert isinstance(plant, Plant)

    class NoAdvance:
        info, inputs = plant.info, plant.inputs

        def reset(self, s):
            return s

    assert not isinstance(NoAdvance(), Plant)


def test_advance_reports_the_models_step(plant):
    m, inp = plant.model, plant.inputs
    s = plant.reset(State(0.31, 1, 7))
    k = 40
    a = Action(tau_eR_nm=250.0, engine_on=1, gear=6)
    rep = plant.advance(s, a, k)
    ref = m.evaluate(m.encoder.x(0.31, 1, 7), m.encoder.u(250.0, 1, 6), inp.v[:, k])
    for name in OUTPUT_NAMES:
        assert rep.values[name] == pytest.approx(float(ref[name][0, 0]), rel=1e-12, abs=1e-12), name
    np.testing.assert_allclose(rep.margins, ref["margins"].ravel(), rtol=1e-12, atol=1e-9)
    assert set(REPORTED_NAMES) <= set(rep.values)
    assert rep.values["soc"] == 0.31
    assert rep.values["soc_next"] == pytest.approx(float(m.encoder.decode_x(ref["x_next"])["soc"][0]))
    assert (rep.values["time_s"], rep.values["wheel_torque_nm"]) == (inp.time_s[k], inp.v[0, k])
    # eq. 34: the applied mode is the next step's previous mode, whether or not x holds it
    assert rep.state == State(rep.values["soc_next"], 1, 6)
    assert plant.info.previous_mode_known == m.extended


def test_a_violated_bound_is_recorded(plant):
    """Engine on at twice its full-load torque: the plant still steps, and says so."""
    s = plant.reset(State(0.30, 1, 6))
    k = 40
    om = float(plant.model.evaluate(plant.model.encoder.x(0.3, 1, 6), plant.model.encoder.u(0.0, 1, 6),
                                    plant.inputs.v[:, k])["omega_mg_radps"][0, 0])
    tmax = float(plant.model.components.engine_max_torque(om))
    rep = plant.advance(s, Action(2 * tmax, 1, 6), k)
    i = MARGIN_NAMES.index("engine_torque_max_nm")
    assert rep.margins[i] == pytest.approx(-tmax, rel=1e-9)
    log = PlantLog(plant.info, s)
    log.append(rep)
    assert log.violating_steps(1e-6).tolist() == [True]


@pytest.mark.parametrize("bad", [State(1.5), State(0.3, 2, 1), State(0.3, 0, 0), State(0.3, 0, 13)])
def test_reset_rejects_a_bad_initial_state(plant, bad):
    with pytest.raises(InputError, match="initial_state"):
        plant.reset(bad)


def test_replay_equals_stepping(plant):
    """The batched open-loop replay and step-by-step advancing give the same log (1e-9)."""
    m = plant.model
    n = plant.info.n_steps
    tau, en, gear = _script(n)
    s0 = plant.reset(State(0.30, 0, 1))
    stepped = PlantLog(plant.info, s0)
    s = s0
    for k in range(n):
        rep = plant.advance(s, Action(float(tau[k]), int(en[k]), int(gear[k])), k)
        stepped.append(rep)
        s = rep.state
    batch = plant.replay(s0, m.encoder.u(tau, en, gear))
    a, b = stepped.columns(), batch.columns()
    assert set(a) == set(b) and len(a["soc"]) == n
    for name in a:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-9, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(stepped.margins, batch.margins, rtol=1e-9, atol=1e-9)
    assert stepped.final_state.soc == pytest.approx(batch.final_state.soc, abs=1e-12)
    assert stepped.final_state == State(stepped.final_state.soc, int(en[-1]), int(gear[-1]))
    np.testing.assert_array_equal(a["saturated"], plant.inputs.saturated)


def test_log_names_what_the_plant_does_not_report(plant):
    log = PlantLog(plant.info, plant.reset(State(0.3)))
    assert log.n_steps == 0 and log.margins.shape == (len(MARGIN_NAMES), 0)
    with pytest.raises(KeyError, match="clutch_slip"):
        log.column("clutch_slip")
