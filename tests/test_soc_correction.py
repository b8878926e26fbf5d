"""Eq. 41 (phev_ocp.closed_loop.soc_corrected_fuel) on fixed regression points with a slope worked
out by hand.  The closed-loop runs are replaced by fixed (SoC(t_f), V_f) pairs, so the test is
about the regression and the correction only; test_closed_loop.py runs it on real controllers."""
from __future__ import annotations

import math

import pytest

import phev_ocp.closed_loop as cl
from phev_ocp.models.encoding import State
from phev_ocp.results import Result


PLANT, START = object(), State(0.3, 1, 4)


def _result(soc_final, fuel_l):
    return Result(status="ok", method="fake", model="bwd", cycle="c",
                  summary={"soc_final": soc_final, "fuel_l": fuel_l})


def _fake_runs(monkeypatch, points):
    """``simulate`` returns ``points[SoC_R]``; records which SoC_R were asked for and checks that
    every run gets the same plant and initial state."""
    asked = []

    def fake_simulate(controller, plant, initial_state, desc=""):
        assert plant is PLANT and initial_state == START
        asked.append(controller)
        return _result(*points[round(controller, 6)])

    monkeypatch.setattr(cl, "simulate", fake_simulate)
    return asked


def test_eq41_collinear_points_give_the_paper_table4_correction(monkeypatch):
    # V_f rises 6.75 L per unit of final SoC (dV_f/dSoC = 6.75, so Delta_V_f = -6.75): Table 4,
    # DUB, RB+ECMS w/GSD: V_f = 2.13 L at SoC(t_f) = 27.78 % -> V_f,corr = 2.28 L
    pts = {0.28: (0.28, 2.20 - 6.75 * 0.02), 0.3: (0.30, 2.20), 0.32: (0.32, 2.20 + 6.75 * 0.02)}
    asked = _fake_runs(monkeypatch, pts)
    out = cl.soc_corrected_fuel(lambda soc_r: soc_r, PLANT, START, 0.30, _result(0.2778, 2.13),
                                offsets=(-0.02, 0.0, 0.02))
    assert asked == pytest.approx([0.28, 0.30, 0.32], abs=1e-12)
    assert out["fuel_corr_delta_v_f_l"] == pytest.approx(-6.75, rel=1e-9)
    assert out["fuel_corr_l"] == pytest.approx(2.13 + 6.75 * (0.30 - 0.2778), rel=1e-9)  # 2.27985
    assert round(out["fuel_corr_l"], 2) == 2.28
    assert out["fuel_corr_soc_reference"] == 0.30
    assert out["fuel_corr_points"][0] == {"soc_reference": pytest.approx(0.28), "soc_final": 0.28,
                                          "fuel_l": pytest.approx(2.065)}
    # a run ending above its target is credited with the charge it keeps
    above = cl.soc_corrected_fuel(lambda soc_r: soc_r, PLANT, START, 0.30, _result(0.3346, 2.30),
                                  offsets=(-0.02, 0.0, 0.02))
    assert above["fuel_corr_l"] == pytest.approx(2.30 - 6.75 * 0.0346, rel=1e-9) and above["fuel_corr_l"] < 2.30


def test_eq41_least_squares_slope_by_hand(monkeypatch):
    # (0.28, 2.10), (0.30, 2.20), (0.32, 2.36): mean (0.30, 2.22),
    # slope = ((-0.02)(-0.12) + 0 + (0.02)(0.14)) / (2 * 0.02^2) = 0.0052 / 0.0008 = 6.5
    pts = {0.26: (0.28, 2.10), 0.3: (0.30, 2.20), 0.34: (0.32, 2.36)}
    _fake_runs(monkeypatch, pts)
    out = cl.soc_corrected_fuel(lambda soc_r: soc_r, PLANT, START, 0.30, _result(0.29, 2.0),
                                offsets=(-0.04, 0.0, 0.04))
    assert out["fuel_corr_delta_v_f_l"] == pytest.approx(-6.5, rel=1e-9)
    assert out["fuel_corr_l"] == pytest.approx(2.0 + 6.5 * 0.01, rel=1e-9)
    # on its target, the correction is nothing
    on = cl.soc_corrected_fuel(lambda soc_r: soc_r, PLANT, START, 0.30, _result(0.30, 2.0),
                               offsets=(-0.04, 0.0, 0.04))
    assert on["fuel_corr_l"] == pytest.approx(2.0, rel=1e-12)


def test_eq41_without_spread_in_final_soc_has_no_slope(monkeypatch):
    _fake_runs(monkeypatch, {0.28: (0.3, 2.1), 0.3: (0.3, 2.2), 0.32: (0.3, 2.3)})
    out = cl.soc_corrected_fuel(lambda soc_r: soc_r, PLANT, START, 0.30, _result(0.29, 2.0),
                                offsets=(-0.02, 0.0, 0.02))
    assert math.isnan(out["fuel_corr_delta_v_f_l"]) and math.isnan(out["fuel_corr_l"])


def test_eq41_progress_names_each_run_by_its_soc_reference_offset(monkeypatch):
    # each closed-loop run of eq. 41 (minutes each on the forward plant) is labelled on the
    # progress bar by its offset from SoC_R, signed, 3 decimals
    labels = []

    def fake_simulate(controller, plant, initial_state, desc=None):
        labels.append(desc)
        return _result(controller, 2.0 + 5.0 * controller)

    monkeypatch.setattr(cl, "simulate", fake_simulate)
    cl.soc_corrected_fuel(lambda soc_r: soc_r, PLANT, START, 0.30, _result(0.29, 2.0), offsets=(-0.02, 0.0, 0.015))
    assert labels == ["eq. 41 run SoC_R-0.020", "eq. 41 run SoC_R+0.000", "eq. 41 run SoC_R+0.015"]
