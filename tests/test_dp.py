"""Tests of the DP solver (phev_ocp.methods.dp: solver, value, options): brute force,
re-simulation, model ordering, infeasibility, option validation, CLI integration and a stored
regression.  The tabulation and the battery table: tests/test_dp_tabulate.py.

Regression data: tests/data/dp_regression.csv, cases and writer in tests/dp_regression.py.
Regenerate (only after an intended change of the model or the DP) with
``python tests/dp_regression.py --write`` and commit the CSV's diff with the change.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from phev_ocp.errors import InputError, project_root
from phev_ocp.methods.dp import DPSolver, ValueFunction, parse_options
from phev_ocp.models.signature import MARGIN_NAMES
from phev_ocp.problem import build_problem, load_problem
from phev_ocp.progress import set_quiet
from phev_ocp.results import TRAJECTORY_COLUMNS, result_from_controls, controls_matrix

set_quiet(True)
ROOT = project_root()
DATA = Path(__file__).parent / "data"
SOC_LO, SOC_HI = 0.295, 0.305
K_F = 1e3


@pytest.fixture(scope="module")
def tiny_csv(tmp_path_factory):
    """A 4-step synthetic acceleration (20 -> 36 km/h): engine use and shifts both pay off."""
    p = tmp_path_factory.mktemp("cyc") / "tiny.csv"
    p.write_text("time_s,speed_kmh\n" + "".join(f"{i},{v}\n" for i, v in enumerate([20, 24, 29, 33, 36])))
    return p


def tiny_problem(csv_path, model, levels, torque_levels=3, **extra):
    solver = {"method": "dp", "soc_min": SOC_LO, "soc_max": SOC_HI, "soc_levels": levels,
              "torque_levels": torque_levels, "k_f": K_F, **extra}
    return build_problem({"cycle": str(csv_path), "model": model, "soc_initial": 0.3, "soc_final": 0.3,
                          "gear_initial": 6, "engine_on_initial": 1 if model == "ext-bwd" else 0,
                          "solver": solver}, "tiny", None)


def brute_force(prob, torque_levels=3, k_f=K_F, band=None):
    """Minimum of fuel + k_f (SoC_N - SoC_f)^2 over *every* control sequence of the DP's control
    set, simulated through ``model.step`` (batched over all partial sequences per step), keeping
    the sequences whose margins are all >= 0 and whose SoC stays in the grid range (and, with
    ``band``, ends within ``band`` of SoC_f: the exact terminal).

    Returns (J_min, the optimal controls as a (nu, N) matrix).
    """
    m, inp = prob.model, prob.inputs
    n, g = inp.n_steps, m.n_gears
    X = prob.x0()[:, None]
    J = np.zeros(1)
    hist = np.zeros((0, 1), dtype=int)  # control index per step for each partial sequence
    ctrl_sets = []
    for k in range(n):
        r0 = m.evaluate(np.tile(prob.x0()[:, None], (1, g)),
                        np.stack([m.u_vector(0, 1, q) for q in range(1, g + 1)], 1), np.tile(inp.v[:, k:k + 1], (1, g)))
        tmax = r0["margins"][MARGIN_NAMES.index("engine_torque_max_nm")].ravel()
        U = [m.u_vector(0, 0, q) for q in range(1, g + 1)]
        for q in range(1, g + 1):
            if tmax[q - 1] > 0:
                U += [m.u_vector(t, 1, q) for t in np.linspace(0, 1, torque_levels) * tmax[q - 1]]
        U = np.array(U).T
        ctrl_sets.append(U)
        nu, ns = U.shape[1], X.shape[1]
        r = m.evaluate(np.repeat(X, nu, axis=1), np.tile(U, (1, ns)), np.tile(inp.v[:, k:k + 1], (1, ns * nu)))
        soc_next = m.encoder.decode_x(r["x_next"])["soc"]
        ok = (r["margins"] >= -1e-9).all(axis=0) & (soc_next >= SOC_LO) & (soc_next <= SOC_HI)
        keep = np.flatnonzero(ok)
        X = r["x_next"][:, keep]
        J = (np.repeat(J, nu) + r["fuel_kg"].ravel())[keep]
        hist = np.vstack([np.repeat(hist, nu, axis=1)[:, keep], (keep % nu)[None, :]])
    soc_n = m.encoder.decode_x(X)["soc"]
    Jt = J + k_f * (soc_n - prob.soc_final) ** 2
    if band is not None:
        Jt = np.where(np.abs(soc_n - prob.soc_final) <= band, Jt, np.inf)
    i = int(np.argmin(Jt))
    Ubest = np.stack([ctrl_sets[k][:, hist[k, i]] for k in range(n)], 1)
    return float(Jt[i]), Ubest


def total_cost(res):
    s = res.summary
    return s["fuel_kg"] + K_F * (s["soc_final"] - 0.3) ** 2


@pytest.mark.parametrize("model", ["bwd", "ext-bwd"])
def test_dp_equals_brute_force_and_error_shrinks(tiny_csv, model):
    prob = tiny_problem(tiny_csv, model, 5)
    j_brute, u_brute = brute_force(prob)
    # the brute-force optimum re-simulated through result_from_controls gives the same number
    rb = result_from_controls(prob.model, prob.inputs, prob.x0(), u_brute, method="brute", cycle="tiny")
    assert rb.status == "ok"
    assert total_cost(rb) == pytest.approx(j_brute, rel=1e-12)
    errs = []
    for levels in (5, 21, 81, 321):
        p = tiny_problem(tiny_csv, model, levels)
        res, vf = DPSolver.from_options(p.solver.options).solve_with_value(p)
        assert res.status == "ok", res.message
        # the penalty terminal (eq. 40): K_f (SoC - SoC_f)^2 on the whole grid, which is its interval
        grid = np.linspace(SOC_LO, SOC_HI, levels)
        np.testing.assert_allclose(vf.V[-1], np.tile(K_F * (grid - 0.3) ** 2, (vf.V.shape[1], 1)), rtol=1e-12)
        np.testing.assert_allclose(vf.bounds[-1], np.tile([SOC_LO, SOC_HI, K_F * 0.005 ** 2, K_F * 0.005 ** 2],
                                                          (vf.V.shape[1], 1)), rtol=1e-9)
        # the DP's sequence is never better than the true optimum (it is one of the sequences) ...
        assert total_cost(res) >= j_brute - 1e-12
        errs.append(abs(res.metadata["dp_cost_kg"] - j_brute))
        if levels >= 21:
            # ... and on a fine enough grid it is the optimum itself
            assert total_cost(res) == pytest.approx(j_brute, rel=1e-9, abs=1e-12)
    # the DP's own predicted optimum differs from brute force only by interpolation error,
    # which shrinks as the SoC grid is refined
    assert errs[-1] < 0.01 * errs[0]
    assert errs[-1] < 1e-5 * j_brute * 100
    assert errs[2] < errs[0] and errs[3] < errs[1]


@pytest.mark.parametrize("model, band, k_f", [("bwd", 0.00147, 1e3), ("ext-bwd", 0.00247, 1e3)])
def test_dp_exact_terminal_with_k_f_equals_brute_force(tiny_csv, model, band, k_f):
    """``terminal: exact`` with K_f > 0: a hard band around SoC_f *and* the quadratic inside it.
    The band's edges lie off the grid nodes, so the boundary values of the terminal interval are
    what the recursion interpolates next to them."""
    prob = tiny_problem(tiny_csv, model, 5)
    j_band, _ = brute_force(prob, k_f=k_f, band=band)
    j_free, _ = brute_force(prob, k_f=k_f)
    j_flat, _ = brute_force(prob, k_f=0.0, band=band)
    assert np.isfinite(j_band) and j_band > j_free  # the band binds ...
    assert j_band > j_flat + 1e-4  # ... and so does the quadratic inside it
    errs = []
    for levels in (21, 81):
        p = tiny_problem(tiny_csv, model, levels, terminal="exact", terminal_band=band, k_f=k_f)
        res, vf = DPSolver.from_options(p.solver.options).solve_with_value(p)
        assert res.status == "ok", res.message
        assert abs(res.summary["soc_final"] - 0.3) <= band + 1e-9
        cost = res.summary["fuel_kg"] + k_f * (res.summary["soc_final"] - 0.3) ** 2
        assert cost >= j_band - 1e-12
        if levels >= 81:
            assert cost == pytest.approx(j_band, rel=1e-9)
        errs.append(abs(res.metadata["dp_cost_kg"] - j_band))
        # the terminal cost itself: the quadratic inside the band, +inf outside, and the band's
        # ends with their quadratic values
        g = p.solver.options
        grid = np.linspace(SOC_LO, SOC_HI, levels)
        inside = np.abs(grid - 0.3) <= band
        want = np.where(inside, k_f * (grid - 0.3) ** 2, np.inf)
        for d in range(vf.V.shape[1]):
            np.testing.assert_allclose(vf.V[-1, d], want, rtol=1e-12, atol=0)
            np.testing.assert_allclose(vf.bounds[-1, d], [0.3 - band, 0.3 + band, k_f * band ** 2, k_f * band ** 2],
                                       rtol=1e-9)
        assert res.metadata["terminal_band"] == band and g["terminal"] == "exact"
        assert vf.V.shape == (5, 24 if model == "ext-bwd" else 1, levels)  # one state for BWD
    assert errs[1] < errs[0]  # the predicted optimum's interpolation error shrinks with the grid


def test_dp_exact_terminal_band_defaults_to_one_grid_step(tiny_csv):
    p = tiny_problem(tiny_csv, "bwd", 41, terminal="exact", k_f=0.0, terminal_tol=0.004)
    res, vf = DPSolver.from_options(p.solver.options).solve_with_value(p)
    h = (SOC_HI - SOC_LO) / 40
    assert res.metadata["terminal_band"] == pytest.approx(h, rel=1e-12)
    assert list(vf.bounds[-1, 0]) == pytest.approx([0.3 - h, 0.3 + h, 0.0, 0.0], abs=1e-15)
    # the band's ends are grid nodes here, and inside it: three finite terminal nodes
    assert np.flatnonzero(np.isfinite(vf.V[-1, 0])).tolist() == [19, 20, 21]
    # a band wider than the grid is cut to the grid
    p = tiny_problem(tiny_csv, "bwd", 41, terminal="exact", k_f=K_F, terminal_band=0.01)
    res, vf = DPSolver.from_options(p.solver.options).solve_with_value(p)
    assert list(vf.bounds[-1, 0]) == pytest.approx([SOC_LO, SOC_HI, K_F * 0.005 ** 2, K_F * 0.005 ** 2], rel=1e-9)
    assert np.isfinite(vf.V[-1, 0]).all()
    # the default band is never wider than terminal_tol
    p = tiny_problem(tiny_csv, "bwd", 41, terminal="exact", k_f=0.0, terminal_tol=1e-4)
    res, _ = DPSolver.from_options(p.solver.options).solve_with_value(p)
    assert res.metadata["terminal_band"] == pytest.approx(1e-4, rel=1e-12)


@pytest.fixture(scope="module")
def short_runs():
    """DP on the first 200 steps of Manhattan with the fast grid, both models."""
    out = {}
    for model in ("bwd", "ext_bwd"):
        p = load_problem(ROOT / "problems" / f"manhattan_{model}.yaml", {"solver": "dp_fast", "horizon_steps": 200})
        out[model] = (p,) + DPSolver.from_options(p.solver.options).solve_with_value(p)
    return out


@pytest.mark.parametrize("model", ["bwd", "ext_bwd"])
def test_resimulation_reproduces_dp(short_runs, model):
    p, res, vf = short_runs[model]
    assert res.status == "ok", res.message
    m = res.metadata
    # fuel: the DP adds the tabulated model outputs of its own controls
    assert res.summary["fuel_kg"] == pytest.approx(m["dp_path_fuel_kg"], rel=1e-3)
    # final SoC: the DP propagated SoC with its battery table; the model agrees
    assert abs(res.summary["soc_final"] - m["dp_path_soc_final"]) < 1e-4
    assert abs(res.summary["soc_final"] - p.soc_final) <= 0.005
    # an independent re-simulation of the trajectory's controls gives the same Result numbers
    tr = res.trajectory
    U = controls_matrix(p.model, tr["engine_torque_ref_nm"], tr["engine_on"], tr["gear"])
    again = result_from_controls(p.model, p.inputs, p.x0(), U, method="x", cycle="x")
    assert again.summary["fuel_kg"] == pytest.approx(res.summary["fuel_kg"], rel=1e-12)


def test_value_function_slope(short_runs):
    p, res, vf = short_runs["bwd"]
    assert isinstance(vf, ValueFunction)
    lam = vf.dV_dsoc(0, p.soc_initial)
    # more charge at the start saves fuel: the cost-to-go falls with SoC
    assert np.isfinite(lam) and lam < 0
    v0 = vf.value(0, p.soc_initial)
    assert v0 == pytest.approx(res.metadata["dp_cost_kg"])
    # finite difference of the interpolated value function agrees with the slope
    h = 2e-3
    fd = (vf.value(0, p.soc_initial + h) - vf.value(0, p.soc_initial - h)) / (2 * h)
    assert lam == pytest.approx(fd, rel=0.2)
    _, _, vfe = short_runs["ext_bwd"]
    assert np.isfinite(vfe.dV_dsoc(0, p.soc_initial, 0, 1))


def test_value_function_known_answers():
    """``ValueFunction.value`` and ``dV_dsoc`` on a hand-made table: grid 0.20 .. 0.40 in steps
    of 0.05, node 0.20 outside the feasible interval [0.23, 0.40] whose lower end costs 1.1."""
    g = np.linspace(0.2, 0.4, 5)
    row = np.array([np.inf, 1.0, 0.8, 0.7, 0.65])
    V = np.full((2, 24, 5), np.inf)
    B = np.tile(np.array([np.inf, -np.inf, np.inf, np.inf]), (2, 24, 1))
    d = 1 * 12 + 3 - 1  # the mode (engine on, gear 3)
    V[0, d], B[0, d] = row, [0.23, 0.40, 1.1, 0.65]
    vf = ValueFunction(soc_grid=g, V=V, bounds=B, extended=True, n_gears=12)
    assert vf.n_steps == 1
    val = lambda soc: vf.value(0, soc, 1, 3)  # noqa: E731
    assert val(0.30) == pytest.approx(0.8, abs=1e-15)
    assert val(0.325) == pytest.approx(0.75, abs=1e-15)
    assert val(0.24) == pytest.approx(1.1 + 0.5 * (1.0 - 1.1), abs=1e-12)  # between the interval's end and 0.25
    assert val(0.22) == np.inf and vf.value(0, 0.30, 0, 3) == np.inf  # outside; another mode
    # slopes: one-sided next to the infinite node and at the top end, central inside
    # nodes: 0.25 -> (0.8 - 1.0) / 0.05 = -4; 0.30 -> (0.7 - 1.0) / 0.1 = -3; 0.35 -> -1.5; 0.40 -> -1
    lam = lambda soc: vf.dV_dsoc(0, soc, 1, 3)  # noqa: E731
    assert lam(0.25) == pytest.approx(-4.0, rel=1e-12)
    assert lam(0.275) == pytest.approx(-3.5, rel=1e-12)
    assert lam(0.35) == pytest.approx(-1.5, rel=1e-12)
    assert lam(0.45) == pytest.approx(-1.0, rel=1e-12)  # clamped to the grid
    assert np.isnan(lam(0.2))  # no two finite neighbours
    # more rows (step 1): finite at the bottom end, infinite at the top, an isolated node
    V[1, 0] = [2.0, 1.0, 0.8, np.inf, np.inf]  # the mode (engine off, gear 1): the default
    V[1, 1] = [np.inf, np.inf, 0.8, np.inf, np.inf]
    assert vf.dV_dsoc(1, 0.20) == pytest.approx(-20.0, rel=1e-12)  # one-sided at the bottom end
    assert vf.dV_dsoc(1, 0.30) == pytest.approx(-4.0, rel=1e-12)  # one-sided below an infinite node
    assert vf.dV_dsoc(1, 0.30) == vf.dV_dsoc(1, 0.30, 0, 1)  # defaults: engine off, gear 1
    assert np.isnan(vf.dV_dsoc(1, 0.30, 0, 2))  # no finite neighbour
    # BWD: one discrete state, whatever the previous mode says
    bwd = ValueFunction(soc_grid=g, V=V[:, d:d + 1], bounds=B[:, d:d + 1], extended=False, n_gears=12)
    assert bwd.value(0, 0.325, 1, 7) == pytest.approx(0.75, abs=1e-15) and bwd.dV_dsoc(0, 0.35) == pytest.approx(-1.5)


def test_value_function_lookup_at_the_grid_and_interval_edges():
    """The recursion's interpolation (``kernels._lookup_v`` through ``ValueFunction.value``) in the
    first and last grid cells, at the grid's ends and within BOUND_TOL beyond them, and in a cell
    cut by the feasible interval's upper end."""
    g = np.linspace(0.2, 0.4, 5)
    V = np.array([[[2.0, 1.0, 0.8, 0.7, 0.5]], [[2.0, 1.0, 0.8, np.inf, np.inf]]])
    B = np.array([[[0.2, 0.4, 2.0, 0.5]], [[0.2, 0.38, 2.0, 0.6]]])
    vf = ValueFunction(soc_grid=g, V=V, bounds=B, extended=False, n_gears=12)
    assert vf.value(0, 0.21) == pytest.approx(2.0 - 0.2 * 1.0, abs=1e-12)  # first cell
    assert vf.value(0, 0.39) == pytest.approx(0.7 - 0.8 * 0.2, abs=1e-12)  # last cell
    assert vf.value(0, 0.40) == pytest.approx(0.5, abs=1e-12)  # the last node, the interval's end
    assert vf.value(0, 0.20) == pytest.approx(2.0, abs=1e-12)
    assert vf.value(0, 0.40 + 5e-10) == pytest.approx(0.5, abs=1e-9)  # within BOUND_TOL: clamped
    assert vf.value(0, 0.20 - 5e-10) == pytest.approx(2.0, abs=1e-9)
    assert vf.value(0, 0.40 + 1e-8) == np.inf and vf.value(0, 0.20 - 1e-8) == np.inf
    # the upper end 0.38 inside the cell 0.35 .. 0.40 (node 0.35 infinite too: between 0.30 and 0.38)
    assert vf.value(1, 0.34) == pytest.approx(0.8 + (0.04 / 0.08) * (0.6 - 0.8), abs=1e-12)
    assert vf.value(1, 0.38) == pytest.approx(0.6, abs=1e-12) and vf.value(1, 0.385) == np.inf


@pytest.mark.parametrize("cycle", ["hdudds", "manhattan", "orange_county"])
def test_ext_bwd_never_below_bwd(cycle):
    """Whole built-in cycles on the fast grid (1-5 s each)."""
    costs = {}
    for model in ("bwd", "ext_bwd"):
        p = load_problem(ROOT / "problems" / f"{cycle}_{model}.yaml", {"solver": "dp_fast"})
        res = DPSolver.from_options(p.solver.options).solve(p)
        assert res.status == "ok", res.message
        kf = p.solver.options["k_f"]
        costs[model] = res.summary["fuel_kg"] + kf * (res.summary["soc_final"] - p.soc_final) ** 2
    # EXT-BWD only adds losses and narrows what the engine delivers
    assert costs["ext_bwd"] >= costs["bwd"] * (1 - 1e-6)


def test_unreachable_soc_final_is_infeasible():
    sets = {"solver": "dp_fast", "horizon_steps": 60, "soc_final": 0.39}
    p = load_problem(ROOT / "problems" / "hdudds_bwd.yaml", sets)
    res = DPSolver.from_options(p.solver.options).solve(p)
    assert res.status == "infeasible"
    assert "not reached" in res.message and "0.39" in res.message
    pe = load_problem(ROOT / "problems" / "hdudds_bwd.yaml", {**sets, "solver.terminal": "exact"})
    rese = DPSolver.from_options(pe.solver.options).solve(pe)
    assert rese.status == "infeasible"
    assert "no control sequence" in rese.message
    assert "fuel_l" not in rese.summary  # no number made of penalties


def test_penalty_mode():
    """Eq. 39 penalties: where a feasible sequence exists the K_g = 1e12 optimum is the
    exclusion optimum; where none exists the optimum's penalties are reported, not a number."""
    base = {"solver": "dp_fast", "horizon_steps": 100}
    fuel = {}
    for mode in ("exclude", "penalty"):
        p = load_problem(ROOT / "problems" / "manhattan_ext_bwd.yaml", {**base, "solver.constraints": mode})
        res = DPSolver.from_options(p.solver.options).solve(p)
        assert res.status == "ok", res.message
        fuel[mode] = res.summary["fuel_kg"]
    assert fuel["penalty"] == pytest.approx(fuel["exclude"], rel=1e-9)
    # a SoC grid starting at SoC_i: the standstill load drains the battery below it at step 0,
    # so every sequence leaves the grid (a bound of the DP's state space)
    tight = {**base, "horizon_steps": 20, "solver.soc_min": 0.3, "solver.soc_max": 0.31}
    p = load_problem(ROOT / "problems" / "hdudds_bwd.yaml", {**tight, "solver.constraints": "penalty"})
    res = DPSolver.from_options(p.solver.options).solve(p)
    assert res.status == "infeasible" and "penalty terms" in res.message, res.message
    assert res.metadata["dp_cost_kg"] is None and res.metadata["dp_cost_penalty_terms"] >= 1
    p = load_problem(ROOT / "problems" / "hdudds_bwd.yaml", tight)
    res = DPSolver.from_options(p.solver.options).solve(p)
    assert res.status == "infeasible" and "no control sequence" in res.message


def test_exact_terminal_constraint_holds():
    p = load_problem(ROOT / "problems" / "hdudds_ext_bwd.yaml",
                     {"solver": "dp_fast", "horizon_steps": 90, "solver.terminal": "exact",
                      "solver.terminal_band": 0.0003, "solver.k_f": 0})
    res = DPSolver.from_options(p.solver.options).solve(p)
    assert res.status == "ok", res.message
    assert abs(res.summary["soc_final"] - 0.3) <= 0.0003 + 2e-5


@pytest.mark.parametrize("opts, field", [
    ({"soc_levels": 1}, "soc_levels"), ({"torque_levels": 1}, "torque_levels"),
    ({"soc_min": 0.4, "soc_max": 0.2}, "soc_max"), ({"soc_levels": 2.5}, "soc_levels"),
    ({"terminal": "hard"}, "terminal"), ({"constraints": "soft"}, "constraints"),
    ({"grid": 3}, "grid"), ({"soc_min": 0.0}, "soc_min"), ({"k_g": -1}, "k_g")])
def test_bad_options_raise_input_error(opts, field):
    with pytest.raises(InputError) as ei:
        parse_options(opts, "solvers/x.yaml")
    assert ei.value.field == field
    assert "\n" not in str(ei.value)


def test_grid_outside_battery_bounds_and_missing_cycle():
    p = load_problem(ROOT / "problems" / "hdudds_bwd.yaml",
                     {"solver": "dp_fast", "horizon_steps": 5, "solver.soc_min": 0.05})
    with pytest.raises(InputError):
        DPSolver.from_options(p.solver.options).solve(p)
    with pytest.raises(InputError):
        load_problem(ROOT / "problems" / "hdudds_bwd.yaml", {"cycle": "no_such_cycle"})


def test_cli_errors_are_one_line(capsys, tmp_path):
    from phev_ocp.cli import main

    rc = main(["solve", str(ROOT / "problems" / "hdudds_bwd.yaml"), "--out", str(tmp_path),
               "--set", "solver=dp_fast", "--set", "solver.soc_levels=1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "soc_levels" in err
    rc = main(["solve", str(ROOT / "problems" / "hdudds_bwd.yaml"), "--out", str(tmp_path),
               "--set", "cycle=no_such_cycle"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1


def test_battery_feasibility_matches_model_margins():
    """The DP's battery bounds (the model's battery margins) equal the step's margins."""
    from phev_ocp.methods.dp import battery_columns, battery_feasible, check_structure

    p = load_problem(ROOT / "problems" / "hdudds_bwd.yaml", {"solver": "dp_fast", "horizon_steps": 5})
    m = p.model
    check_structure(m)  # raises if a tabulated output depended on SoC
    rng = np.random.default_rng(1)
    n = 400
    soc = rng.uniform(0.2, 0.4, n)
    k = 3
    u = m.encoder.u(np.zeros(n), 0.0, rng.integers(1, m.n_gears + 1, n))
    # the M/G alone on a range of wheel torques, plus an auxiliary load, covers feasible and
    # infeasible battery powers in both directions
    v = np.tile(p.inputs.v[:, k:k + 1], (1, n))
    v[0] = rng.uniform(-15000, 15000, n)
    idx = [MARGIN_NAMES.index(x) for x in ("battery_discharge_current_a", "battery_charge_current_a",
                                           "battery_power_discriminant_v2")]
    seen = set()
    for aux in (-300e3, 0.0, 300e3):
        r = m.evaluate(m.encoder.x(soc), u, v, np.array([aux]))
        batt = battery_columns(m, soc, r["p_batt_w"].ravel())
        ours = battery_feasible(batt)
        theirs = (r["margins"][idx] >= -1e-9).all(axis=0)
        np.testing.assert_array_equal(ours, theirs)
        np.testing.assert_allclose(batt["soc_next"], m.encoder.decode_x(r["x_next"])["soc"], rtol=0, atol=1e-15)
        seen |= set(ours.tolist())
    assert seen == {True, False}


def test_cli_solve_writes_result_files(tmp_path):
    from phev_ocp.cli import main

    out = tmp_path / "run"
    rc = main(["--quiet", "solve", str(ROOT / "problems" / "manhattan_ext_bwd.yaml"), "--out", str(out),
               "--set", "solver=dp_fast", "--set", "horizon_steps=120"])
    assert rc == 0
    r = json.loads((out / "result.json").read_text())
    for key in ("status", "cycle", "model", "method", "fuel_l", "soc_initial", "soc_final", "n_engine_on",
                "n_gear_shifts", "distance_km", "wall_s"):
        assert key in r, key
    assert r["status"] == "ok" and r["method"] == "dp" and r["model"] == "ext-bwd" and r["cycle"] == "manhattan"
    with open(out / "trajectory.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 120
    for col in ("time_s", "speed_kmh", "soc", "gear", "engine_on", "engine_torque_ref_nm", "engine_torque_nm",
                "mg_torque_nm", "battery_power_kw", "fuel_g"):
        assert col in rows[0], col
    assert sum(float(x["fuel_g"]) for x in rows) / 1e3 == pytest.approx(r["fuel_kg"], rel=1e-4)
    for png in ("soc.png", "fuel.png", "gear_engine.png", "bsfc.png"):
        assert (out / png).stat().st_size > 5000, png
    assert set(TRAJECTORY_COLUMNS) <= set(rows[0])


def test_regression_against_stored_csv():
    """Every column of tests/data/dp_regression.csv, recomputed (its provenance: the file's ``#``
    lines; regenerate with ``python tests/dp_regression.py --write``, never from a test)."""
    from dp_regression import FIELDS, TOLERANCES, compute_rows, read_rows

    header, stored = read_rows()
    assert header == FIELDS
    rows = compute_rows()
    assert len(stored) == len(rows)
    for old, new in zip(stored, rows):
        case = (old["cycle"], old["model"], old["horizon_steps"])
        assert (old["cycle"], old["model"], int(old["horizon_steps"]), old["preset"]) == \
            (new["cycle"], new["model"], new["horizon_steps"], new["preset"])
        for k in FIELDS[4:]:
            if k in TOLERANCES:
                kind, tol = TOLERANCES[k]
                want = float(old[k])
                assert new[k] == (pytest.approx(want, rel=tol) if kind == "rel" else pytest.approx(want, abs=tol)), \
                    (case, k)
            elif k.startswith("n_"):
                assert new[k] == int(old[k]), (case, k)
            else:
                assert str(new[k]) == old[k], (case, k)


def test_dp_reports_the_recursion_threads(tiny_csv):
    """``recursion_threads`` (read by the DP benchmark study): the option's thread count, and for
    ``threads: 0`` every core; the value function names its model and cycle."""
    import os

    for threads, want in ((1, 1), (0, os.cpu_count() or 1)):
        p = tiny_problem(tiny_csv, "bwd", 5, threads=threads)
        res, vf = DPSolver.from_options(p.solver.options).solve_with_value(p)
        assert res.status == "ok", res.message
        assert res.metadata["recursion_threads"] == want
        assert vf.metadata == {"model": "bwd", "cycle": p.inputs.cycle_name}


def test_dp_threads_choose_the_recursion_kernel_and_its_thread_count(tiny_csv, monkeypatch):
    """docs/dp.md: ``threads: 1`` runs the serial kernel; ``threads: 2`` the parallel one on 2
    numba threads (at most NUMBA_NUM_THREADS), whatever numba was set to before; ``threads: 0``
    every core, and one (the serial kernel) where the core count is unknown (``os.cpu_count()``
    is None)."""
    import os

    import numba
    from phev_ocp.methods.dp import solver as dp_solver
    from phev_ocp.methods.dp.kernels import kernels

    real, calls = kernels(), []

    def spy(key):
        def run(*args):
            calls.append((key, numba.get_num_threads()))
            return real[key](*args)
        return run

    spied = {**real, "backward_step": spy("backward_step"), "backward_step_serial": spy("backward_step_serial")}
    monkeypatch.setattr(dp_solver, "kernels", lambda: spied)
    n_before = numba.get_num_threads()
    try:
        cases = [(1, "backward_step_serial", None), (2, "backward_step", min(2, numba.config.NUMBA_NUM_THREADS))]
        for threads, key, n_numba in cases:
            numba.set_num_threads(1)
            calls.clear()
            p = tiny_problem(tiny_csv, "bwd", 5, threads=threads)
            res = DPSolver.from_options(p.solver.options).solve(p)
            assert res.status == "ok", res.message
            assert [c[0] for c in calls] == [key] * p.inputs.n_steps, threads  # one call per step
            if n_numba is not None:
                assert {c[1] for c in calls} == {n_numba}, threads
        monkeypatch.setattr(os, "cpu_count", lambda: None)
        calls.clear()
        p = tiny_problem(tiny_csv, "bwd", 5, threads=0)
        res = DPSolver.from_options(p.solver.options).solve(p)
        assert res.status == "ok", res.message
        assert res.metadata["recursion_threads"] == 1
        assert [c[0] for c in calls] == ["backward_step_serial"] * p.inputs.n_steps
    finally:
        numba.set_num_threads(n_before)


def test_dp_reports_the_steps_where_no_control_keeps_the_bounds(tiny_csv, tmp_path):
    """A step where no control of the DP's set keeps every bound of eq. 39 in any state is solved
    with the K_g penalty and reported by number (``relaxed_steps``, the message, status
    infeasible).  Here EXT-BWD from the engine off in gear 1 at 50 km/h asked for 90 km/h one
    second later: checked by hand below through ``model.step``, every control of the DP's set
    (engine off in every gear, on at 0, 1/2 and full torque) violates a bound at step 0."""
    csv_path = tmp_path / "surge.csv"
    csv_path.write_text("time_s,speed_kmh\n0,50\n1,90\n2,90\n")
    p = build_problem({"cycle": str(csv_path), "model": "ext-bwd", "soc_initial": 0.3, "soc_final": 0.3,
                       "gear_initial": 1, "engine_on_initial": 0,
                       "solver": {"method": "dp", "soc_min": 0.25, "soc_max": 0.35, "soc_levels": 21,
                                  "torque_levels": 3, "k_f": 0.0}}, "surge", None)
    m, g = p.model, p.model.n_gears
    x0 = np.tile(p.x0()[:, None], (1, g))
    v0 = np.tile(p.inputs.v[:, :1], (1, g))
    r0 = m.evaluate(x0, np.stack([m.u_vector(0, 1, q) for q in range(1, g + 1)], 1), v0)
    tmax = r0["margins"][MARGIN_NAMES.index("engine_torque_max_nm")].ravel()
    U = [m.u_vector(0, 0, q) for q in range(1, g + 1)]
    U += [m.u_vector(t, 1, q) for q in range(1, g + 1) if tmax[q - 1] > 0 for t in np.linspace(0, 1, 3) * tmax[q - 1]]
    U = np.array(U).T
    r = m.evaluate(np.tile(p.x0()[:, None], (1, U.shape[1])), U, np.tile(p.inputs.v[:, :1], (1, U.shape[1])))
    assert (r["margins"].min(axis=0) < -1e-6).all()  # every control breaks a bound, clearly
    res = DPSolver.from_options(p.solver.options).solve(p)
    relaxed = res.metadata["relaxed_steps"]
    assert relaxed[:1] == [0]
    assert res.status == "infeasible"
    assert res.message.startswith(f"dp: at steps {relaxed} no control keeps every bound of eq. 39 in any state")
    # and where every step has a feasible control, none is listed
    q = tiny_problem(tiny_csv, "bwd", 5)
    assert DPSolver.from_options(q.solver.options).solve(q).metadata["relaxed_steps"] == []


def test_value_function_slope_next_to_an_infinite_node_is_nan():
    """``dV_dsoc`` between the last finite node and an infinite one: the infinite node has no
    two finite neighbours, its slope is NaN, and so is the interpolated slope between the nodes
    (NaN, not an infinite slope from a difference with +inf)."""
    g = np.linspace(0.2, 0.4, 5)
    V = np.array([[[1.0, 0.8, np.inf, np.inf, np.inf]]])
    B = np.array([[[0.2, 0.28, 1.0, 0.72]]])
    vf = ValueFunction(soc_grid=g, V=V, bounds=B, extended=False, n_gears=12)
    # nodes 0.20 and 0.25: one-sided, (0.8 - 1.0) / 0.05 = -4
    assert vf.dV_dsoc(0, 0.20) == pytest.approx(-4.0, rel=1e-12)
    assert vf.dV_dsoc(0, 0.22) == pytest.approx(-4.0, rel=1e-12)
    assert vf.dV_dsoc(0, 0.25) == pytest.approx(-4.0, rel=1e-12)
    for soc in (0.26, 0.27, 0.30, 0.35, 0.40):
        assert np.isnan(vf.dV_dsoc(0, soc)), soc


def test_dp_progress_names_the_backward_recursion(tiny_csv, capsys):
    """The backward recursion's progress bar on stderr says what runs: ``dp <model> backward``."""
    p = tiny_problem(tiny_csv, "bwd", 5)
    set_quiet(False)
    try:
        res = DPSolver.from_options(p.solver.options).solve(p)
    finally:
        set_quiet(True)
    assert res.status == "ok", res.message
    assert "dp bwd backward" in capsys.readouterr().err


def test_value_function_defaults_to_the_engine_off_in_gear_1():
    """``value`` and ``dV_dsoc`` without a previous mode read EXT-BWD's mode (engine off, gear 1),
    not (engine on, gear 1) nor (engine off, gear 2): three rows with their own known numbers."""
    g = np.linspace(0.2, 0.4, 5)
    V = np.full((1, 24, 5), np.inf)
    B = np.tile(np.array([0.2, 0.4, np.inf, np.inf]), (1, 24, 1))
    rows = {(0, 1): [1.0, 0.8, 0.6, 0.4, 0.2], (1, 1): [5.0, 4.0, 3.0, 2.0, 1.0], (0, 2): [9.0, 9.5, 10.0, 10.5, 11.0]}
    for (en, gear), row in rows.items():
        d = en * 12 + gear - 1
        V[0, d], B[0, d, 2:] = row, [row[0], row[-1]]
    vf = ValueFunction(soc_grid=g, V=V, bounds=B, extended=True, n_gears=12)
    # 0.325 halfway between the nodes 0.30 and 0.35 of each row; slopes (row[i+1] - row[i-1]) / 0.1
    assert vf.value(0, 0.325) == pytest.approx(0.5, abs=1e-12)
    assert vf.value(0, 0.325, 1, 1) == pytest.approx(2.5, abs=1e-12)
    assert vf.value(0, 0.325, 0, 2) == pytest.approx(10.25, abs=1e-12)
    assert vf.dV_dsoc(0, 0.30) == pytest.approx(-4.0, rel=1e-12)
    assert vf.dV_dsoc(0, 0.30, 1, 1) == pytest.approx(-20.0, rel=1e-12)
