"""Known answers of the Result summary (phev_ocp.results.result_from_log): N_e and N_g of
Tables 3-4, fuel, distance and the status, on hand-made plant logs whose answers are counted by
hand in each test; and the Result's own files (result.json, trajectory.csv, extra tables), arrays
and DataFrame, on a Result built by hand."""
from __future__ import annotations

import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from phev_ocp.models.encoding import State
from phev_ocp.plants.base import PlantInfo, PlantLog
from phev_ocp.results import TRAJECTORY_COLUMNS, Result, result_from_log, trajectory_csv

DENSITY = 0.832  # kg/L, any value: the test divides by it itself
MARGINS = ("a", "b")


def make_log(engine_on, gear, *, known=True, en_prev0=0, gear_prev0=1, speed_kmh=None, fuel_kg=None,
             margins=None, dt_s=1.0, deficit=0.0, deficit_tol=float("inf"), notices=()):
    n = len(gear)
    info = PlantInfo(name="test-plant", cycle="hand-made", dt_s=dt_s, n_steps=n, margin_names=MARGINS,
                     previous_mode_known=known, fuel_density_kg_per_l=DENSITY, speed_deficit_kmh=deficit,
                     worst_deficit_step=0, speed_deficit_tol_kmh=deficit_tol, notices=notices)
    log = PlantLog(info, State(0.31, en_prev0, gear_prev0))
    speed = np.full(n, 36.0) if speed_kmh is None else np.asarray(speed_kmh, float)
    fuel = np.full(n, 1e-4) if fuel_kg is None else np.asarray(fuel_kg, float)
    cols = {
        "time_s": np.arange(n) * dt_s, "speed_mps": speed / 3.6, "wheel_torque_nm": np.zeros(n),
        "soc": np.linspace(0.31, 0.30, n), "soc_next": np.linspace(0.31, 0.30, n),
        "tau_eR_nm": 100.0 * np.asarray(engine_on, float), "engine_on": np.asarray(engine_on, float),
        "gear": np.asarray(gear, float), "tau_e_nm": np.zeros(n), "tau_mg_nm": np.zeros(n),
        "omega_e_radps": np.zeros(n), "omega_mg_radps": np.zeros(n), "p_batt_w": np.zeros(n),
        "fuel_kg": fuel, "brake_power_w": np.zeros(n), "p_dyn_loss_w": np.zeros(n), "r_c": np.zeros(n),
        "saturated": np.zeros(n),
    }
    m = np.ones((len(MARGINS), n)) if margins is None else np.asarray(margins, float)
    last = State(0.29, int(engine_on[-1]) if n else en_prev0, int(gear[-1]) if n else gear_prev0)
    log.extend(cols, m, last)
    return log


def summary(log, **kw):
    return result_from_log(log, method="hand", **kw)


# engine:  off->on at 0 (if off before), toggles 1->0 at 2, 0->1 at 4, 1->0 at 5, 0->1 at 6
EN = [1, 1, 0, 0, 1, 0, 1]
GEAR = [6, 6, 7, 7, 7, 5, 5]


def test_counts_with_the_previous_mode_known():
    r = summary(make_log(EN, GEAR, en_prev0=0, gear_prev0=6))
    assert r.summary["n_engine_on"] == 3  # starts at steps 0, 4, 6; the stops do not count
    assert r.summary["n_gear_shifts"] == 2  # 6->7 at 2, 7->5 at 5
    # the engine already running and a different gear before step 0
    r = summary(make_log(EN, GEAR, en_prev0=1, gear_prev0=4))
    assert r.summary["n_engine_on"] == 2
    assert r.summary["n_gear_shifts"] == 3  # 4->6 at step 0 counts too


def test_counts_without_the_previous_mode():
    """A plant that does not know the mode before step 0 counts the engine as off and the first
    gear as no shift, whatever its initial state holds."""
    r = summary(make_log(EN, GEAR, known=False, en_prev0=1, gear_prev0=2))
    assert r.summary["n_engine_on"] == 3
    assert r.summary["n_gear_shifts"] == 2
    r = summary(make_log([0, 1, 1], [3, 3, 3], known=False, en_prev0=1, gear_prev0=9))
    assert (r.summary["n_engine_on"], r.summary["n_gear_shifts"]) == (1, 0)
    # the first gear is the one before step 0: only the shift 3->4 at step 1 counts
    r = summary(make_log([0, 0, 0], [3, 4, 4], known=False, en_prev0=0, gear_prev0=4))
    assert r.summary["n_gear_shifts"] == 1
    r = summary(make_log([], [], known=False, en_prev0=1, gear_prev0=3))
    assert (r.summary["n_engine_on"], r.summary["n_gear_shifts"], r.summary["n_steps"]) == (0, 0, 0)


def test_standstill_counts_nothing_and_the_first_start_after_it_counts():
    speed = [0, 0, 0, 0, 10, 20, 20, 0, 0]
    en = [0, 0, 0, 0, 0, 1, 1, 0, 0]
    gear = [1, 1, 1, 1, 1, 2, 2, 2, 2]
    r = summary(make_log(en, gear, speed_kmh=speed, en_prev0=0, gear_prev0=1))
    assert (r.summary["n_engine_on"], r.summary["n_gear_shifts"]) == (1, 1)
    # a relaxed engine status is rounded to the nearest integer before counting
    r = summary(make_log([0.2, 0.8, 0.9, 0.1, 0.6], [1] * 5, en_prev0=0, gear_prev0=1))
    assert r.summary["n_engine_on"] == 2


def test_an_empty_log_counts_nothing():
    r = summary(make_log([], [], en_prev0=0, gear_prev0=3))
    assert (r.summary["n_engine_on"], r.summary["n_gear_shifts"], r.summary["n_steps"]) == (0, 0, 0)


def test_fuel_distance_and_soc_figures():
    fuel = [1e-4, 2e-4, 0.0, 0.0, 3e-4, 0.0, 4e-4]
    speed = [0, 18, 36, 36, 72, 36, 0]
    r = summary(make_log(EN, GEAR, fuel_kg=fuel, speed_kmh=speed, dt_s=0.5), soc_target=0.3)
    s = r.summary
    assert s["fuel_kg"] == pytest.approx(1e-3, rel=1e-12)
    assert s["fuel_l"] == pytest.approx(1e-3 / DENSITY, rel=1e-12)
    assert s["distance_km"] == pytest.approx(sum(speed) / 3.6 * 0.5 / 1000, rel=1e-12)
    assert (s["soc_initial"], s["soc_final"], s["soc_target"], s["n_steps"]) == (0.31, 0.29, 0.3, 7)
    assert r.status == "ok" and r.model == "test-plant" and r.cycle == "hand-made"
    np.testing.assert_allclose(r.trajectory["fuel_g"], np.asarray(fuel) * 1e3, rtol=1e-12)
    np.testing.assert_allclose(r.trajectory["speed_kmh"], speed, rtol=1e-12)


def test_a_violated_bound_is_infeasible_and_named():
    m = np.ones((2, 7))
    m[1, 4] = -1e-3
    r = summary(make_log(EN, GEAR, margins=m))
    assert r.status == "infeasible"
    assert "violates b by -0.001 at step 4" in r.message
    assert r.metadata["violated_bounds"] == [{"bound": "b", "worst": -1e-3, "step": 4}]
    # within the tolerance it is not a violation
    m[1, 4] = -1e-7
    assert summary(make_log(EN, GEAR, margins=m)).status == "ok"
    # a bound met exactly (margin 0, e.g. the engine-off torque reference at its minimum 0) is
    # not violated, even with no tolerance
    m[1, 4] = 0.0
    r = summary(make_log(EN, GEAR, margins=m), feasibility_tol=0.0)
    assert (r.status, r.metadata["violated_bounds"]) == ("ok", [])


def test_the_plant_notices_are_the_result_notices_unless_the_caller_gives_its_own():
    said = ("hand-made: 2 steps asked for more wheel torque than the powertrain can deliver",)
    r = summary(make_log(EN, GEAR, notices=said))
    assert r.metadata["notices"] == list(said)
    assert summary(make_log(EN, GEAR)).metadata["notices"] == []
    r = summary(make_log(EN, GEAR, notices=said), metadata={"notices": ["the caller's"], "k": 1})
    assert r.metadata["notices"] == ["the caller's"] and r.metadata["k"] == 1


def test_a_speed_deficit_beyond_its_tolerance_is_infeasible():
    assert summary(make_log(EN, GEAR, deficit=0.5, deficit_tol=1.0)).status == "ok"
    r = summary(make_log(EN, GEAR, deficit=1.5, deficit_tol=1.0))
    assert r.status == "infeasible" and "lags it by 1.5 km/h" in r.message
    # max_speed_deficit_kmh = 0 allows no lag: a run that follows the cycle exactly is ok
    assert summary(make_log(EN, GEAR, deficit=0.0, deficit_tol=0.0)).status == "ok"
    assert summary(make_log(EN, GEAR, deficit=1e-3, deficit_tol=0.0)).status == "infeasible"


# ------------------------------------------------------------------ the Result's files ---------
# A Result built by hand: the standard columns time_s, soc, gear, two more columns (a list and
# a float array, sorted after the standard ones in every table), a NaN, numpy scalars in the
# summary and numpy values, a tuple and an infinity in the metadata.
def hand_result(**kw):
    traj = {"zeta_extra": np.array([1.5, -2.0, 1e-7]), "gear": np.array([6, 7, 7]), "alpha_extra": [3, 4, 5],
            "time_s": np.array([0.0, 1.0, 2.0]), "soc": np.array([0.3, 0.2999994, np.nan])}
    return Result(status="infeasible", method="hand", model="test-plant", cycle="hand-made", trajectory=traj,
                  summary={"fuel_l": np.float64(0.125), "n_engine_on": np.int64(3)},
                  metadata={"violated_bounds": [{"bound": "b", "worst": -1e-3, "step": np.int64(4)}],
                            "grid": np.array([0.1, np.inf]), "converged": np.bool_(True), "pair": (1, 2.5)},
                  message="violates b", **kw)


HAND_JSON = {"status": "infeasible", "message": "violates b", "cycle": "hand-made", "model": "test-plant",
             "method": "hand", "fuel_l": 0.125, "n_engine_on": 3,
             "metadata": {"violated_bounds": [{"bound": "b", "worst": -1e-3, "step": 4}], "grid": [0.1, None],
                          "converged": True, "pair": [1, 2.5]}}
# columns: the standard ones in TRAJECTORY_COLUMNS order, then the others sorted; integers as
# integers, floats to 6 significant digits, NaN as an empty field
HAND_CSV = ("time_s,soc,gear,alpha_extra,zeta_extra\n"
            "0,0.3,6,3,1.5\n"
            "1,0.299999,7,4,-2\n"
            "2,,7,5,1e-07\n")


def test_to_json_dict_is_plain_json_with_every_field():
    d = hand_result().to_json_dict()
    assert d == HAND_JSON
    assert type(d["n_engine_on"]) is int and type(d["fuel_l"]) is float
    assert type(d["metadata"]["converged"]) is bool and type(d["metadata"]["violated_bounds"][0]["step"]) is int
    assert json.loads(json.dumps(d)) == HAND_JSON


def test_trajectory_csv_known_text():
    assert trajectory_csv(hand_result().trajectory) == HAND_CSV


def test_write_puts_json_csv_and_extra_tables_into_the_folder(tmp_path):
    out = tmp_path / "run"
    paths = hand_result(extra_csv={"trace.csv": "a,b\n1,2\n"}).write(out, plots=False)
    assert paths == [out / "result.json", out / "trajectory.csv", out / "trace.csv"]
    assert sorted(p.name for p in out.iterdir()) == ["result.json", "trace.csv", "trajectory.csv"]
    assert json.loads((out / "result.json").read_text()) == HAND_JSON
    assert (out / "trajectory.csv").read_text() == HAND_CSV
    assert (out / "trace.csv").read_text() == "a,b\n1,2\n"


@pytest.mark.parametrize("name", ["sub/x.csv", "x.txt", "trajectory.csv", "result.json"])
def test_write_refuses_an_extra_table_name_and_keeps_the_previous_folder(tmp_path, name):
    out = tmp_path / "run"
    hand_result().write(out, plots=False)
    before = {p.name: p.read_text() for p in out.iterdir()}
    with pytest.raises(ValueError, match="extra_csv name"):
        hand_result(extra_csv={name: "a\n1\n"}).write(out, plots=False)
    assert {p.name: p.read_text() for p in out.iterdir()} == before


def test_write_with_plots_and_plot_into_a_folder(tmp_path, monkeypatch):
    """Result.write and Result.plot hand the Result itself and the folder to plot_result (a
    stand-in here, that records its arguments and writes one file: the real plots are drawn by
    tests/test_api.py and tests/test_fileio.py, and importing matplotlib alone takes ~1 s)."""
    import phev_ocp.plots

    calls = []

    def plot_result(result, out_dir=None, model=None):
        calls.append((result, out_dir))
        Path(out_dir).mkdir(parents=True, exist_ok=True)  # as plot_result does
        (Path(out_dir) / "soc.png").write_bytes(b"png")
        return [Path(out_dir) / "soc.png"]

    monkeypatch.setattr(phev_ocp.plots, "plot_result", plot_result)
    r = hand_result()
    out = tmp_path / "run"
    assert r.write(out) == [out / "result.json", out / "trajectory.csv", out / "soc.png"]
    assert (out / "soc.png").read_bytes() == b"png" and (out / "trajectory.csv").read_text() == HAND_CSV
    # drawn into the staging folder beside out, which then became out
    assert len(calls) == 1 and calls[0][0] is r and Path(calls[0][1]).parent == tmp_path
    assert r.plot(tmp_path / "figs") == [tmp_path / "figs" / "soc.png"]
    assert calls[1][0] is r and Path(calls[1][1]) == tmp_path / "figs"
    r.write(tmp_path / "no_plots", plots=False)
    assert len(calls) == 2


def test_arrays_and_to_pandas_hold_the_trajectory(monkeypatch):
    r = hand_result()
    a = r.arrays()
    assert sorted(a) == sorted(r.trajectory)
    for k, v in r.trajectory.items():
        assert isinstance(a[k], np.ndarray)
        np.testing.assert_array_equal(a[k], np.asarray(v))
    # pandas is not a dependency: a stand-in DataFrame that keeps the columns it is given
    monkeypatch.setitem(sys.modules, "pandas", types.SimpleNamespace(DataFrame=dict))
    df = r.to_pandas()
    assert list(df) == ["time_s", "soc", "gear", "alpha_extra", "zeta_extra"]
    for k, v in df.items():
        np.testing.assert_array_equal(v, np.asarray(r.trajectory[k]))


def test_to_pandas_without_pandas_says_how_to_get_it(monkeypatch):
    # None in sys.modules makes ``import pandas`` raise ImportError, as where it is not installed
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r"to_pandas needs pandas: pip install pandas"):
        hand_result().to_pandas()


# ------------------------------------------------------------------ result_from_controls ---------
def _standstill_inputs(n):
    from phev_ocp.models.inputs import ExternalInputs

    z = np.zeros(n)
    return ExternalInputs(cycle_name="standstill", v=np.zeros((3, n)), time_s=np.arange(n, dtype=float), speed_mps=z,
                          accel_mps2=z, grade_rad=z, m_add_kg=z, demand_tau_w_nm=z, saturated=np.zeros(n, bool),
                          speed_deficit_kmh=0.0, distance_km=0.0)


def test_result_from_controls_passes_message_soc_target_and_tolerance():
    """The re-simulated Result keeps the caller's cycle label, message, SoC target and feasibility tolerance.
    At standstill with the engine off, a torque reference of -0.5 Nm at step 1 changes no physics
    (the engine is off) and violates only ``engine_torque_min_nm`` (its margin is tau_eR) by 0.5."""
    from phev_ocp.models import build_model
    from phev_ocp.results import controls_matrix, result_from_controls

    bwd = build_model("bwd")
    U = controls_matrix(bwd, [0.0, -0.5, 0.0], [0, 0, 0], [1, 1, 1])
    # the Result is named after the caller's cycle label, not the inputs' cycle name
    run = dict(method="hand", cycle="standstill, first 3 s", message="given", soc_target=0.55)
    r = result_from_controls(bwd, _standstill_inputs(3), bwd.x_vector(0.5), U, feasibility_tol=1.0, **run)
    assert (r.status, r.message, r.summary["soc_target"]) == ("ok", "given", 0.55)
    assert (r.cycle, r.method, r.model) == ("standstill, first 3 s", "hand", "bwd")
    assert r.metadata["violated_bounds"] == []
    r = result_from_controls(bwd, _standstill_inputs(3), bwd.x_vector(0.5), U, feasibility_tol=0.4, **run)
    assert r.status == "infeasible"
    assert r.message.startswith("given; re-simulation violates engine_torque_min_nm by -0.5 at step 1 ")
    assert r.metadata["violated_bounds"] == [{"bound": "engine_torque_min_nm", "worst": -0.5, "step": 1}]


def test_result_from_controls_defaults_and_what_it_hands_on():
    """Without a message or tolerance the Result has no message of its own and the default
    tolerance (1e-6) sees the 0.5 Nm violation; the caller's metadata, summary entries and run-time
    parameters reach the Result.  ``p_batt_w`` is eq. 7 + the auxiliary load, so a 5 kW
    ``aux_power_w`` adds 5 kW to the battery power of every step."""
    from phev_ocp.models import build_model
    from phev_ocp.results import controls_matrix, result_from_controls

    bwd = build_model("bwd")
    U = controls_matrix(bwd, [0.0, -0.5, 0.0], [0, 0, 0], [1, 1, 1])
    r = result_from_controls(bwd, _standstill_inputs(3), bwd.x_vector(0.5), U, method="hand", cycle="c")
    assert r.status == "infeasible"
    assert r.message.startswith("re-simulation violates engine_torque_min_nm by -0.5 at step 1 ")
    U = controls_matrix(bwd, [0.0, 0.0, 0.0], [0, 0, 0], [1, 1, 1])
    r0 = result_from_controls(bwd, _standstill_inputs(3), bwd.x_vector(0.5), U, method="hand", cycle="c")
    r = result_from_controls(bwd, _standstill_inputs(3), bwd.x_vector(0.5), U, method="hand", cycle="c",
                             metadata={"solver": "by hand"}, summary_extra={"iterations": 7}, p=[5000.0])
    assert (r0.status, r0.message, r.status, r.message) == ("ok", "", "ok", "")
    assert r.metadata["solver"] == "by hand" and r.summary["iterations"] == 7
    np.testing.assert_allclose(r.trajectory["battery_power_kw"] - r0.trajectory["battery_power_kw"], 5.0, rtol=1e-12)
    # a solve that failed stays failed, however clean its re-simulation
    r = result_from_controls(bwd, _standstill_inputs(3), bwd.x_vector(0.5), U, method="hand", cycle="c",
                             status="failed", message="solver stopped")
    assert (r.status, r.message) == ("failed", "solver stopped")


# ------------------------------------------------------------------ result_from_log, column by column ---------
def _log_of(cols, *, margins=None, deficit=0.0, deficit_step=0, deficit_tol=float("inf"), dt_s=0.5):
    """A plant log of the columns ``cols`` (every column a plant reports, given by the test)."""
    n = len(cols["gear"])
    info = PlantInfo(name="test-plant", cycle="hand-made", dt_s=dt_s, n_steps=n, margin_names=MARGINS,
                     previous_mode_known=True, fuel_density_kg_per_l=DENSITY, speed_deficit_kmh=deficit,
                     worst_deficit_step=deficit_step, speed_deficit_tol_kmh=deficit_tol)
    log = PlantLog(info, State(0.31, 0, int(cols["gear"][0])))
    log.extend(cols, np.ones((len(MARGINS), n)) if margins is None else margins, State(0.3, 0, int(cols["gear"][-1])))
    return log


TWO_STEPS = {
    "time_s": [0.0, 0.5], "speed_mps": [10.0, 5.0], "soc": [0.31, 0.305], "soc_next": [0.305, 0.3],
    "gear": [3.0, 4.0], "engine_on": [1.0, 0.0], "tau_eR_nm": [120.0, 0.0], "tau_e_nm": [100.0, 0.0],
    "tau_mg_nm": [-50.0, 80.0], "p_batt_w": [-2000.0, 3000.0], "fuel_kg": [2e-4, 0.0],
    "omega_e_radps": [100.0, 0.0], "omega_mg_radps": [200.0, 150.0], "wheel_torque_nm": [1500.0, -300.0],
    "brake_power_w": [0.0, 4000.0], "p_dyn_loss_w": [500.0, 0.0], "r_c": [0.25, 0.0], "saturated": [0.0, 1.0],
}


def test_every_trajectory_column_is_the_plant_column_in_its_unit():
    r = summary(_log_of(TWO_STEPS, deficit=0.75))
    rpm = 30.0 / math.pi
    want = {"time_s": [0.0, 0.5], "speed_kmh": [36.0, 18.0], "soc": [0.31, 0.305], "gear": [3, 4],
            "engine_on": [1.0, 0.0], "engine_torque_ref_nm": [120.0, 0.0], "engine_torque_nm": [100.0, 0.0],
            "mg_torque_nm": [-50.0, 80.0], "battery_power_kw": [-2.0, 3.0], "fuel_g": [0.2, 0.0],
            "engine_speed_rpm": [100.0 * rpm, 0.0], "mg_speed_rpm": [200.0 * rpm, 150.0 * rpm],
            "wheel_torque_nm": [1500.0, -300.0], "brake_power_kw": [0.0, 4.0], "p_dyn_loss_kw": [0.5, 0.0],
            "r_c": [0.25, 0.0]}
    assert list(r.trajectory) == list(TRAJECTORY_COLUMNS) == list(want)
    for name, val in want.items():
        np.testing.assert_allclose(r.trajectory[name], val, rtol=1e-12, atol=0, err_msg=name)
    assert r.trajectory["gear"].dtype.kind == "i"
    s = r.summary
    assert (s["n_steps"], s["n_saturated_steps"], s["n_engine_on"], s["n_gear_shifts"]) == (2, 1, 1, 1)
    assert s["distance_km"] == pytest.approx(15.0 * 0.5 / 1000.0, rel=1e-12)
    # no step cut by the plant: the deficit is the cycle's own (within its tolerance here)
    assert s["speed_deficit_kmh"] == 0.75 and "n_plant_saturated_steps" not in s and r.status == "ok"


def test_a_one_step_run_counts_its_start_and_shift_against_the_previous_mode():
    r = summary(make_log([1], [5], en_prev0=0, gear_prev0=4))
    assert (r.summary["n_engine_on"], r.summary["n_gear_shifts"]) == (1, 1)
    r = summary(make_log([0], [4], en_prev0=1, gear_prev0=4))
    assert (r.summary["n_engine_on"], r.summary["n_gear_shifts"]) == (0, 0)


def test_steps_cut_by_the_plant_set_the_speed_deficit():
    """A plant that cut traction reports the speed lost (``speed_lag_kmh``) and the torque cut
    (``torque_deficit_nm``) per step: the run's deficit is the larger of the worst lag and the
    cycle's own, at its step."""
    cols = {k: v * 2 for k, v in TWO_STEPS.items()}
    cols["time_s"] = [0.0, 0.5, 1.0, 1.5]
    # any torque cut counts, a fraction of a N m too
    cols.update(speed_lag_kmh=[0.0, 0.8, 2.5, 1.0], torque_deficit_nm=[0.0, 50.0, 0.0, 0.25])
    r = summary(_log_of(cols, deficit=0.5, deficit_step=3, deficit_tol=3.0))
    assert (r.status, r.summary["speed_deficit_kmh"], r.summary["n_plant_saturated_steps"]) == ("ok", 2.5, 2)
    r = summary(_log_of(cols, deficit=0.5, deficit_step=3, deficit_tol=2.0))
    assert r.status == "infeasible"
    assert r.message == ("the powertrain cannot drive this cycle: the speed lags it by 2.5 km/h at step 2 "
                         "(max_speed_deficit_kmh = 2)")
    # the cycle's own deficit is larger: it stays, at its step; no step cut: no count
    cols["torque_deficit_nm"] = [0.0] * 4
    r = summary(_log_of(cols, deficit=3.5, deficit_step=1, deficit_tol=2.0))
    assert r.summary["speed_deficit_kmh"] == 3.5 and "n_plant_saturated_steps" not in r.summary
    assert r.message.endswith("lags it by 3.5 km/h at step 1 (max_speed_deficit_kmh = 2)")


def test_a_violated_bound_and_a_speed_deficit_are_both_named():
    m = np.ones((2, 2))
    m[0, 1] = -0.25
    r = summary(_log_of(TWO_STEPS, margins=m, deficit=1.5, deficit_tol=1.0), message="given")
    assert r.status == "infeasible"
    assert r.message == ("given; re-simulation violates a by -0.25 at step 1 (1 bounds violated); the powertrain "
                         "cannot drive this cycle: the speed lags it by 1.5 km/h at step 0 (max_speed_deficit_kmh = 1)")


@pytest.mark.parametrize("column,k", [("fuel_kg", 1), ("soc_next", 0)])
def test_a_non_finite_fuel_or_soc_is_infeasible(column, k):
    cols = dict(TWO_STEPS)
    cols[column] = [float("nan") if i == k else v for i, v in enumerate(cols[column])]
    r = summary(_log_of(cols))
    assert (r.status, r.message) == ("infeasible", f"the plant reports a non-finite fuel or SoC at step {k}")
    # a message of the caller's is kept before it
    r = summary(_log_of(cols), message="converged")
    assert r.message == f"converged; the plant reports a non-finite fuel or SoC at step {k}"
    # a run that failed already keeps its status and message
    r = summary(_log_of(cols), status="failed", message="solver stopped")
    assert (r.status, r.message) == ("failed", "solver stopped")


def test_a_result_with_an_unknown_status_is_refused_by_name():
    with pytest.raises(ValueError, match=r"^status 'done' not in \('ok', 'infeasible', 'failed'\)$"):
        Result(status="done", method="hand", model="test-plant", cycle="hand-made")
