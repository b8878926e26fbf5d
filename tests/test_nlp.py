"""Relaxed / rounded NLP and their integer recovery (short horizons: the whole file is < 3 min)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import casadi as ca

from phev_ocp.errors import InputError
from phev_ocp.problem import load_problem, solve
from phev_ocp.registry import SOLVERS, load_plugins
from phev_ocp.results import controls_matrix, rollout

load_plugins()
N_SHORT = 30


def _problem(solver, n=N_SHORT, name="hdudds_bwd", **sets):
    return load_problem(f"problems/{name}.yaml", {"solver": solver, "horizon_steps": n, **sets})


def test_bad_options_raise_input_error_naming_them():
    cls = SOLVERS.get("nlp-rounded")
    with pytest.raises(InputError, match="bogus"):
        cls.from_options({"bogus": 1}, "x.yaml")
    with pytest.raises(InputError, match="max_rounding_attempts"):
        cls.from_options({"max_rounding_attempts": 3}, "x.yaml")
    # the pruned rounding and relaxation variants are gone, not silently accepted
    for gone in ({"gear_rounding": "sur"}, {"min_dwell_steps": 3}):
        with pytest.raises(InputError, match="unknown option"):
            cls.from_options(gone, "x.yaml")
    with pytest.raises(InputError, match="warm_start"):
        SOLVERS.get("nlp-relaxed").from_options({"warm_start": "magic"}, "x.yaml")
    with pytest.raises(InputError, match="relaxed_transients.*dropped or lifted"):
        SOLVERS.get("nlp-relaxed").from_options({"relaxed_transients": "model"}, "x.yaml")


@pytest.mark.parametrize("preset, plugin, name, value, said", [
    ("ipopt_relaxed", "ipopt", "max_iter", "fifty", "IPOPT: type mismatch"),
    ("ipopt_relaxed", "ipopt", "no_such_option", 1, "IPOPT: No such IPOPT option"),
    ("ipopt_relaxed", "ipopt", "mu_strategy", "sometimes", "IPOPT: Invalid options.*Allowed: one of monotone, adaptive"),
    ("ipopt_relaxed", "ipopt", "tol", -1.0, "IPOPT: Invalid options.*Allowed: 0 < x <= \\+inf"),
    ("bonmin", "bonmin", "no_such_option", 1, "Bonmin: No such BONMIN option"),
    ("bonmin", "bonmin", "algorithm", "B-XX", "Bonmin: Invalid options")])
def test_an_option_the_solver_rejects_is_an_input_error_at_load_time(preset, plugin, name, value, said, capfd):
    from phev_ocp.problem import make_solver, parse_sets

    with pytest.raises(InputError, match=f"{plugin}.{name} = .*{said}"):
        make_solver(_problem(preset, **{f"solver.{plugin}.{name}": value}))
    make_solver(_problem(preset, **{f"solver.{plugin}.print_level" if plugin == "ipopt" else "solver.bonmin.bb_log_level": 5}))
    assert capfd.readouterr().out == ""  # the checks print nothing, even at a verbose print level
    # valid ones of every type pass, and `1e-6` (a string to YAML 1.1) is read as a number
    sets = parse_sets(["solver.ipopt.max_iter=5", "solver.ipopt.mu_strategy=adaptive", "solver.ipopt.tol=1e-6"])
    solver = make_solver(_problem("ipopt_relaxed", **sets))
    assert solver.options["ipopt"] == {"max_iter": 5, "mu_strategy": "adaptive", "tol": 1e-6}


@pytest.mark.parametrize("name", ["hdudds_bwd", "hdudds_ext_bwd"])
def test_relaxed_nlp_equals_model_at_one_hot_points(name):
    from phev_ocp.ocp.horizon import FUEL_SCALE, Terminal, horizon_ocp

    pr = _problem("ipopt_relaxed", 20, name)
    m, inp = pr.model, pr.inputs
    n = inp.n_steps
    rng = np.random.default_rng(1)
    gear = rng.integers(3, 9, n)
    en = (rng.random(n) > 0.5).astype(float)
    tau = en * rng.uniform(0, 400, n)
    U = controls_matrix(m, tau, en, gear)
    x0 = pr.x0()
    sim = rollout(m, inp, x0, U)
    b = horizon_ocp(m, n, "relaxed")
    soc_end = np.append(sim["x"][0, 1:], sim["x_final"][0])
    w = b.layout.w.pack(soc=soc_end, tau_eR_nm=tau, brake_w_nm=0.0, engine_on=en,
                        gear_w=m.encoder.decode_u(U)["gear_weights"])
    p = b.parameters(x0, inp.v, Terminal.exact(pr.soc_final))
    fg = ca.Function("fg", [b.nlp["x"], b.nlp["p"]], [b.nlp["f"], b.nlp["g"]])
    f, g = (np.asarray(a).ravel() for a in fg(w, p))
    assert f[0] * FUEL_SCALE == pytest.approx(sim["fuel_kg"].sum(), rel=1e-9, abs=1e-12)
    dyn = g[0::b.m_per]
    assert np.abs(dyn).max() < 1e-8  # the rollout's SoC satisfies the NLP's dynamics


@pytest.mark.parametrize("name,kind,n", [("hdudds_ext_bwd", "relaxed", 8), ("hdudds_bwd", "relaxed", 8),
                                         ("hdudds_ext_bwd", "fixed", 8), ("hdudds_ext_bwd", "relaxed", 5)])
def test_compiled_stage_derivatives_equal_casadi_ad_of_the_whole_nlp(name, kind, n, monkeypatch):
    """The stage-wise gradient, Jacobian and Lagrangian Hessian handed to IPOPT equal CasADi's AD
    of the assembled NLP (which is what IPOPT would otherwise get), at a random interior point.
    The 5-step case runs without a C compiler (CasADi's virtual machine)."""
    from phev_ocp import codegen
    from phev_ocp.ocp.horizon import horizon_ocp

    if n == 5:
        monkeypatch.setattr(codegen, "compiled_functions", lambda *a, **k: None)
    pr = _problem("ipopt_relaxed", n, name)
    m, inp = pr.model, pr.inputs
    n = inp.n_steps
    b = horizon_ocp(m, n, kind)
    assert b.derivatives.backend == ("casadi-vm" if n == 5 else "c")
    nlp, lay = b.nlp, b.layout
    rng = np.random.default_rng(3)
    w = rng.uniform(0.05, 0.9, nlp["x"].size1())
    en = rng.uniform(0.2, 0.8, n)
    gw = rng.dirichlet(np.ones(m.n_gears), n).T
    x0 = m.encoder.x(0.3, 1, 4)
    # steps alternate between a point inside the maps' tables and points whose map arguments are
    # clamped (hard braking at speed, high torque at crawl): the lifted maps of ocp.derivatives
    # must match the model on both sides of the clamps
    v = np.tile(np.array([[900.0, -6000.0, 4000.0], [30.0, 95.0, 1.5], [29.0, 94.0, 1.4]]), (1, n))[:, :n]
    fixed = {} if kind != "fixed" else {"engine_on": en, "gear_w": gw}
    p = lay.p.pack(v=v, x0=x0, p_model=m.default_p(), terminal=np.zeros(0), **fixed)
    out = m.evaluate(m.encoder.x(0.3), m.encoder.u(0.0, 0.0, 1), v[:, 1])  # the braking step, gear 1
    om, tq = out["omega_mg_radps"].item(), out["tau_mg_nm"].item()
    clamped = np.asarray(ca.DM(m.components.maps["mg_electric_power"].arguments(om, tq))).ravel()
    assert not np.allclose(clamped, [om, tq])  # this step does exercise a clamp
    lam_g = rng.normal(size=nlp["g"].size1())
    lag = 0.7 * nlp["f"] + ca.dot(ca.SX(lam_g), nlp["g"])
    ref = ca.Function("ref", [nlp["x"], nlp["p"]],
                      [ca.gradient(nlp["f"], nlp["x"]), ca.jacobian(nlp["g"], nlp["x"]),
                       ca.triu(ca.hessian(lag, nlp["x"])[0]), nlp["f"], nlp["g"]])(w, p)
    d = b.derivatives
    f, grad = d.grad_f(w, p)
    g, jac = d.jac_g(w, p)
    hess = d.hess_lag(w, p, 0.7, lam_g)
    def close(a, r):
        a, r = np.asarray(ca.densify(a)), np.asarray(ca.densify(r))
        assert np.abs(a - r).max() <= 1e-9 * max(1.0, np.abs(r).max())
    for a, r in ((grad, ref[0]), (jac, ref[1]), (hess, ref[2]), (f, ref[3]), (g, ref[4])):
        close(a, r)
    assert float(ca.norm_inf(ca.densify(ref[2]))) > 0  # a Hessian that is not trivially zero


def test_relaxed_converges_and_rounded_is_integer_feasible_and_compared_with_dp():
    # A 30-step horizon moves SoC by ~1e-3, so fuel is very sensitive to SoC(t_f) and to DP's
    # terminal tolerance: every method is compared at DP's own final SoC, with a fine SoC grid.
    assert "dp" in SOLVERS  # the DP is part of the package: a cross-check must not skip
    dp = solve(_problem("dp_paper", **{"solver.soc_levels": 1001}))
    assert dp.status == "ok"
    socf = dp.summary["soc_final"]
    relaxed = solve(_problem("ipopt_relaxed", soc_final=socf))
    assert relaxed.status == "ok", relaxed.message
    assert relaxed.method == "nlp-relaxed"
    assert relaxed.metadata["return_status"] == "Solve_Succeeded"
    rounded = solve(_problem("nlp_rounded", soc_final=socf))
    assert rounded.status == "ok", rounded.message
    assert rounded.method == "nlp-rounded"
    t = rounded.trajectory
    assert set(np.unique(t["engine_on"])) <= {0.0, 1.0}
    assert abs(rounded.summary["soc_final"] - socf) < 1e-6
    # the reported fuel is the model's re-simulation of the integer controls
    pr = _problem("nlp_rounded")
    U = controls_matrix(pr.model, t["engine_torque_ref_nm"], t["engine_on"], t["gear"])
    sim = rollout(pr.model, pr.inputs, pr.x0(), U)
    assert sim["fuel_kg"].sum() == pytest.approx(rounded.summary["fuel_kg"], rel=1e-9)
    # IPOPT returns a *local* optimum of the non-convex relaxation: here it lies 0.6 % above DP
    # (docs/nlp.md, "What the relaxed value bounds"); far above DP would be a bug
    assert relaxed.summary["fuel_l"] <= dp.summary["fuel_l"] * 1.02
    # the integer NLP result is within the 3 % of DP, and cannot beat DP by more than
    # DP's grid error
    assert dp.summary["fuel_l"] * 0.99 <= rounded.summary["fuel_l"] <= dp.summary["fuel_l"] * 1.03


def test_ext_bwd_relaxation_without_transients_converges_and_bounds_dp():
    """``relaxed_transients: dropped`` solves the model with its transient scales at 0 (docs/nlp.md):
    it converges, lies below DP on the full model, and the rounded result uses the full model."""
    n = 60
    drop = {"solver.relaxed_transients": "dropped"}
    dp = solve(_problem("dp_paper", n=n, name="hdudds_ext_bwd", **{"solver.soc_levels": 1001}))
    assert dp.status == "ok"
    socf = dp.summary["soc_final"]
    relaxed = solve(_problem("ipopt_relaxed", n=n, name="hdudds_ext_bwd", soc_final=socf, **drop))
    assert relaxed.status == "ok", relaxed.message
    assert relaxed.metadata["transients_dropped"] is True
    assert "without its transient terms" in relaxed.message  # said, not only flagged
    assert relaxed.summary["fuel_l"] < dp.summary["fuel_l"]
    rounded = solve(_problem("nlp_rounded", n=n, name="hdudds_ext_bwd", soc_final=socf, **drop))
    assert rounded.status == "ok", rounded.message
    assert rounded.metadata["relaxed"]["transients_dropped"] is True
    assert rounded.metadata["rounding"]["price_source"] == "relaxed NLP multipliers"
    # the reported fuel includes the transients: the model's own re-simulation with default p
    pr = _problem("nlp_rounded", n=n, name="hdudds_ext_bwd")
    t = rounded.trajectory
    U = controls_matrix(pr.model, t["engine_torque_ref_nm"], t["engine_on"], t["gear"])
    sim = rollout(pr.model, pr.inputs, pr.x0(), U)
    assert sim["fuel_kg"].sum() == pytest.approx(rounded.summary["fuel_kg"], rel=1e-9)
    assert dp.summary["fuel_l"] * 0.99 <= rounded.summary["fuel_l"] <= dp.summary["fuel_l"] * 1.03
    # Bonmin's integers must be optimal for the model itself: it keeps the transients
    assert solve(_problem("bonmin", n=4, name="hdudds_ext_bwd")).metadata["transients_dropped"] is False


def test_dp_warm_start_cache_tells_parameter_sets_and_time_steps_apart(monkeypatch):
    """A sweep in one process: the same cycle and targets with other parameters (or another
    step length) must get its own DP, the same problem loaded again the cached one."""
    import phev_ocp.problem as problem_mod
    from phev_ocp.methods import nlp

    monkeypatch.setattr(nlp, "_DP_CACHE", {})
    calls = []
    real = problem_mod.solve
    monkeypatch.setattr(problem_mod, "solve", lambda pr: calls.append(pr) or real(pr))
    base = _problem("nlp_rounded", 20)
    r0 = nlp.dp_reference(base)
    assert nlp.dp_reference(_problem("nlp_rounded", 20)) is r0 and len(calls) == 1
    heavy = _problem("nlp_rounded", 20, **{"param_overrides.battery.aux_power_w": 9000.0})
    assert heavy.model.params.battery.aux_power_w == 9000.0
    r1 = nlp.dp_reference(heavy)
    assert len(calls) == 2 and r1 is not r0
    assert r1.summary["soc_final"] < r0.summary["soc_final"]  # the auxiliaries drain the battery
    nlp.dp_reference(_problem("nlp_rounded", 20, time_step_s=0.5))
    assert len(calls) == 3


def test_costate_is_the_sensitivity_of_fuel_to_the_final_soc():
    """The price of charge reported by the NLP (from IPOPT's multipliers of the SoC-defect rows)
    equals the finite-difference change of the optimal fuel with SoC_f, for fixed integers."""
    dp = solve(_problem("dp_fast"))
    t = dp.trajectory
    solver = SOLVERS.get("nlp-rounded").from_options({})
    socf, dsoc = 0.2998, 2e-4
    r = [solver.resolve_fixed(_problem("nlp_rounded", soc_final=s), t["gear"], t["engine_on"],
                              t["engine_torque_ref_nm"]) for s in (socf - dsoc / 2, socf + dsoc / 2)]
    assert all(x.status == "ok" for x in r), [x.message for x in r]
    fd = (r[1].summary["fuel_kg"] - r[0].summary["fuel_kg"]) / dsoc
    price = 0.5 * (r[0].trajectory["costate_kg_per_soc"][-1] + r[1].trajectory["costate_kg_per_soc"][-1])
    assert fd > 0  # more charge at the end costs fuel
    assert price == pytest.approx(fd, rel=0.05)


def test_non_converging_ipopt_is_failed_never_ok():
    r = solve(_problem("ipopt_relaxed", **{"solver.ipopt": {"max_iter": 2}}))
    assert r.status == "failed"
    assert "Maximum_Iterations_Exceeded" in r.message
    assert len(r.trajectory["soc"]) == N_SHORT  # the last iterate, re-simulated


def test_cli_solve_relaxed(tmp_path):
    from phev_ocp.cli import main

    out = tmp_path / "o"
    rc = main(["--quiet", "solve", "problems/hdudds_bwd.yaml", "--out", str(out), "--set", "solver=ipopt_relaxed",
               "--set", f"horizon_steps={N_SHORT}", "--no-plots"])
    assert rc == 0
    d = json.loads((out / "result.json").read_text())
    assert d["method"] == "nlp-relaxed" and d["status"] == "ok"
    assert (out / "trajectory.csv").is_file()
    assert main(["solve", "problems/hdudds_bwd.yaml", "--out", str(out), "--set", "solver=ipopt_relaxed",
                 "--set", "solver.nonsense=1"]) == 2


def _tiny_problem(tmp_path, solver, soc_final=0.30, n=6, start_s=14):
    """manhattan from t = start_s (accelerating 8 -> 30 km/h, the engine is worth starting) over
    n steps: a CS problem small enough for Bonmin."""
    from pathlib import Path

    from phev_ocp.errors import project_root
    from phev_ocp.problem import build_problem

    rows = (project_root() / "cycles" / "manhattan.csv").read_text().splitlines()
    sel = rows[1 + start_s: 2 + start_s + n]
    csv = tmp_path / "tiny.csv"
    csv.write_text("time_s,speed_kmh\n" + "\n".join(f"{i},{r.split(',')[1]}" for i, r in enumerate(sel)) + "\n")
    data = {"name": "tiny", "cycle": str(csv), "model": "bwd", "soc_initial": 0.30, "soc_final": soc_final,
            "engine_on_initial": 0, "gear_initial": 1, "solver": solver}
    return build_problem(data, str(tmp_path / "tiny.yaml"), Path(tmp_path))


# A DP fine enough for a 6-step problem: SoC moves ~1e-4 per step, so the grid spacing is 5e-5
# (not dp_fast's 2.5e-3), and 60 torque levels (~16 N m apart).
TINY_DP = {"method": "dp", "soc_min": 0.295, "soc_max": 0.305, "soc_levels": 201, "torque_levels": 60,
           "constraints": "exclude", "k_g": 1e12, "terminal": "penalty", "k_f": 1e4, "terminal_tol": 0.0005,
           "p_levels": 1001}


def test_bonmin_agrees_with_dp_on_a_tiny_horizon(tmp_path):
    assert "dp" in SOLVERS  # the DP is part of the package: a cross-check must not skip
    dp = solve(_tiny_problem(tmp_path, TINY_DP))
    assert dp.status == "ok", dp.message
    assert dp.summary["n_engine_on"] >= 1  # the problem is not trivially electric
    # DP's terminal penalty has a tolerance: ask Bonmin for DP's own SoC(t_f), which DP's
    # controls reach, so both are compared at the same final SoC.
    socf = float(dp.summary["soc_final"])
    bon = solve(_tiny_problem(tmp_path, {"method": "minlp", "bonmin": {"time_limit": 60}}, soc_final=socf))
    assert bon.method == "minlp"
    assert bon.status == "ok", bon.message
    assert set(np.unique(bon.trajectory["engine_on"])) <= {0.0, 1.0}
    assert bon.summary["soc_final"] == pytest.approx(socf, abs=1e-6)
    # Both are exact re-simulations of integer control sequences at the same SoC(t_f).  DP is
    # optimal only up to its torque grid (~16 N m) and SoC interpolation; Bonmin's B-BB is exact
    # for convex MINLPs only (this one is not), so neither bounds the other strictly: they must
    # agree within the 1 %.
    assert bon.summary["fuel_l"] == pytest.approx(dp.summary["fuel_l"], rel=0.01)


def test_bonmin_refuses_long_horizons_as_failed():
    r = solve(_problem("bonmin", 70))
    assert r.status == "failed" and "max_steps" in r.message


def _presets():
    from phev_ocp.errors import project_root

    names = sorted(p.stem for p in (project_root() / "solvers").glob("*.yaml"))
    assert len(names) >= 6
    return names


@pytest.mark.parametrize("preset", _presets())
def test_every_solver_preset_loads_and_validates(preset):
    from phev_ocp.problem import load_solver_preset

    sp = load_solver_preset(preset)
    solver = SOLVERS.get(sp.method).from_options(sp.options, sp.source)
    assert hasattr(solver, "solve")


@pytest.mark.parametrize("quiet", [False, True])
def test_ipopt_iterations_are_counted_on_stderr_unless_quiet(quiet, capsys):
    from phev_ocp import progress

    was = progress.is_quiet()
    progress.set_quiet(quiet)
    try:
        r = solve(_problem("ipopt_relaxed", 40))
    finally:
        progress.set_quiet(was)
    out, err = capsys.readouterr()
    assert r.metadata["iter_count"] > 0
    assert out == ""
    assert ("nlp-relaxed ipopt (relaxed, 40 steps)" in err) == (not quiet)
    if quiet:
        assert err == ""
