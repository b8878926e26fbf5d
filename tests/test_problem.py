"""Problem loading: the step length T_d is a problem setting (time_step_s)."""
import numpy as np
import pytest

from phev_ocp.errors import InputError
from phev_ocp.models import build_model
from phev_ocp.problem import load_problem


def test_time_step_resamples_the_cycle_and_discretises_the_model():
    p1 = load_problem("manhattan_bwd")
    p05 = load_problem("manhattan_bwd", {"time_step_s": 0.5})
    assert p05.model.dt_s == 0.5 and p1.model.dt_s == 1.0
    assert p05.n_steps == pytest.approx(2 * p1.n_steps, abs=2)
    assert np.allclose(np.diff(p05.inputs.time_s), 0.5)
    # the same distance at either step
    assert p05.inputs.distance_km == pytest.approx(p1.inputs.distance_km, rel=2e-3)


def test_horizon_cut_applies_after_resampling():
    p = load_problem("hdudds_bwd", {"time_step_s": 0.5, "horizon_steps": 10})
    assert p.n_steps == 10
    assert p.inputs.time_s[-1] == pytest.approx(4.5)


@pytest.mark.parametrize("bad", [0, -1, 1e-6, 1000, "fast", True])
def test_a_bad_time_step_is_refused_by_name(bad):
    with pytest.raises(InputError, match="time_step_s"):
        load_problem("hdudds_bwd", {"time_step_s": bad})


def test_the_vehicle_file_holds_no_step_length():
    with pytest.raises(InputError, match="time_step_s"):
        load_problem("hdudds_bwd", {"param_overrides.sample_time_s": 0.5})


def test_soc_update_and_r_c_follow_the_step():
    """Eq. 6 integrates over T_d; r_c is a dead time, so its fraction of the step scales 1/T_d."""
    a, b = build_model("ext-bwd", dt_s=1.0), build_model("ext-bwd", dt_s=0.5)
    x = a.encoder.x(0.3, 0, 8)
    u = a.encoder.u(300.0, 1, 8)  # an engine start in the same gear
    v = [2000.0, 20.0, 20.0]
    ra, rb = a.evaluate(x, u, v), b.evaluate(x, u, v)
    t = a.params.transient
    assert float(ra["r_c"][0, 0]) == pytest.approx(t.rc_engine_on_fraction)
    assert float(rb["r_c"][0, 0]) == pytest.approx(min(1.0, t.rc_engine_on_fraction * t.rc_reference_step_s / 0.5))
    # the same engine torque and battery power give half the SoC change over half the step
    x_b = b.encoder.x(0.3, 1, 8)
    ra2, rb2 = a.evaluate(x_b, u, v), b.evaluate(x_b, u, v)
    assert float(rb2["p_batt_w"][0, 0]) == pytest.approx(float(ra2["p_batt_w"][0, 0]), rel=1e-12)
    da = float(ra2["x_next"][0, 0]) - 0.3
    db = float(rb2["x_next"][0, 0]) - 0.3
    assert db == pytest.approx(0.5 * da, rel=1e-12)
