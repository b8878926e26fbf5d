"""Known answers of the Result summary (phev_ocp.results.result_from_log): N_e and N_g of
Tables 3-4, fuel, distance and the status, on hand-made plant logs whose answers are counted by
hand in each test."""
from __future__ import annotations

import numpy as np
import pytest

from phev_ocp.models.encoding import State
from phev_ocp.plants.base import PlantInfo, PlantLog
from phev_ocp.results import result_from_log

DENSITY = 0.832  # kg/L, any value: the test divides by it itself
MARGINS = ("a", "b")


def make_log(engine_on, gear, *, known=True, en_prev0=0, gear_prev0=1, speed_kmh=None, fuel_kg=None,
             margins=None, dt_s=1.0, deficit=0.0, deficit_tol=float("inf")):
    n = len(gear)
    info = PlantInfo(name="test-plant", cycle="hand-made", dt_s=dt_s, n_steps=n, margin_names=MARGINS,
                     previous_mode_known=known, fuel_density_kg_per_l=DENSITY, speed_deficit_kmh=deficit,
                     worst_deficit_step=0, speed_deficit_tol_kmh=deficit_tol)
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


def test_a_speed_deficit_beyond_its_tolerance_is_infeasible():
    assert summary(make_log(EN, GEAR, deficit=0.5, deficit_tol=1.0)).status == "ok"
    r = summary(make_log(EN, GEAR, deficit=1.5, deficit_tol=1.0))
    assert r.status == "infeasible" and "lags it by 1.5 km/h" in r.message
