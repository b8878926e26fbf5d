"""Tests of phev_ocp.methods.dp.tabulate: the battery table against the model's battery margins,
and the per-step candidates against the one mode enumerator (phev_ocp.models.modes)."""
from __future__ import annotations

import numpy as np
import pytest

from phev_ocp.methods.dp import parse_options, tabulation_evaluator
from phev_ocp.methods.dp.tabulate import POWER_MARGINS, build_battery_table, tabulate_steps
from phev_ocp.models.modes import MARGIN_TOL, candidates, screen_modes
from phev_ocp.models.powertrain import BATTERY_MARGIN_NAMES
from phev_ocp.problem import load_problem, problems_dir
from phev_ocp.progress import set_quiet

set_quiet(True)


@pytest.fixture(scope="module")
def prob():
    return load_problem(problems_dir() / "hdudds_ext_bwd.yaml", {"solver": "dp_fast", "horizon_steps": 60})


def _power_margins_ok(model, soc, p):
    """Every battery bound but the SoC's (the grid's) holds, asked of ``model.battery_margins``."""
    mg = np.asarray(model.battery_margins.map(soc.size)(soc[None, :], p[None, :]))
    rows = [BATTERY_MARGIN_NAMES.index(n) for n in POWER_MARGINS]
    return (mg[rows] >= -MARGIN_TOL).all(axis=0)


@pytest.mark.parametrize("codegen", [True, False])
def test_battery_table_interval_agrees_with_model_margins(prob, codegen):
    m = prob.model
    grid = np.linspace(0.2, 0.4, 41)
    bt = build_battery_table(m, grid, 501, codegen=codegen)
    assert np.all(np.isfinite(bt.p_lo)) and np.all(bt.p_lo < 0) and np.all(bt.p_hi > 0)
    # the interval's ends are feasible, one table step beyond them is not
    assert _power_margins_ok(m, grid, bt.p_lo).all() and _power_margins_ok(m, grid, bt.p_hi).all()
    assert not _power_margins_ok(m, grid, bt.p_lo - bt.dp).any()
    assert not _power_margins_ok(m, grid, bt.p_hi + bt.dp).any()
    # and everything between them is feasible (one interval)
    fr = np.linspace(0, 1, 7)
    S = np.repeat(grid, fr.size)
    P = (bt.p_lo[:, None] + fr[None, :] * (bt.p_hi - bt.p_lo)[:, None]).ravel()
    assert _power_margins_ok(m, S, P).all()
    # soc_next is the model's battery Function at the table's nodes
    j = np.array([0, 250, 500])
    ref = np.asarray(m.battery.map(grid.size * j.size)(np.tile(grid, j.size)[None, :],
                                                      np.repeat(bt.p0 + j * bt.dp, grid.size)[None, :])[0])
    np.testing.assert_allclose(bt.soc_next[j].ravel(), ref.ravel(), rtol=0, atol=1e-15)


def test_candidates_are_the_mode_enumerators(prob):
    """Each step's controls are ``candidates`` of the model's own screen (``model.evaluate``),
    though the DP screens on its compiled evaluation."""
    o = parse_options(prob.solver.options)
    m = prob.model
    tab = tabulate_steps(prob, o, tabulation_evaluator(m, o.codegen), 0, (-np.inf, np.inf))
    screen = screen_modes(m, prob.inputs.v)
    enc = m.encoder
    for k in range(prob.n_steps):
        c = candidates(screen, k, o.torque_levels)
        sl = slice(tab.c_off[k], tab.c_off[k + 1])
        np.testing.assert_array_equal(tab.gear[sl], c.gear)
        np.testing.assert_array_equal(tab.en[sl], c.engine_on)
        np.testing.assert_allclose(tab.tau[sl], c.tau_eR_nm, rtol=1e-13, atol=1e-9)
        np.testing.assert_array_equal(tab.nextd[sl], enc.mode(c.engine_on, c.gear))
    assert tab.en.any() and (tab.en == 0).any()
