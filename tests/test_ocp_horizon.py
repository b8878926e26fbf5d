"""The horizon OCP (phev_ocp.ocp.horizon) and the model outputs it is built from (< 1 min)."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from phev_ocp.errors import InputError
from phev_ocp.models.signature import MARGIN_NAMES, OUTPUT_NAMES
from phev_ocp.ocp import Terminal, horizon_ocp
from phev_ocp.ocp.horizon import FUEL_SCALE, HorizonSolution
from phev_ocp.problem import load_problem, solve
from phev_ocp.progress import set_quiet
from phev_ocp.registry import load_plugins

load_plugins()
set_quiet(True)


def _problem(name="manhattan_bwd", solver="dp_fast", **sets):
    return load_problem(f"problems/{name}.yaml", {"solver": solver, **sets})


# ---- the model outputs the OCP uses -------------------------------------------------------
@pytest.mark.parametrize("name", ["manhattan_bwd", "manhattan_ext_bwd"])
def test_engine_on_outputs_are_the_models_own_at_integer_points(name):
    pr = _problem(name, horizon_steps=80)
    m, inp = pr.model, pr.inputs
    enc = m.encoder
    rng = np.random.default_rng(2)
    n = inp.n_steps
    gear = rng.integers(1, m.n_gears + 1, n)
    en = rng.integers(0, 2, n)
    tau = rng.uniform(0, 900, n)
    X = enc.x(rng.uniform(0.25, 0.35, n), rng.integers(0, 2, n), rng.integers(1, m.n_gears + 1, n))
    out = {k: np.squeeze(a) for k, a in m.evaluate(X, enc.u(tau, en, gear), inp.v).items()}
    on = {k: np.squeeze(a) for k, a in m.evaluate(X, enc.u(tau, 1, gear), inp.v).items()}
    margin = {nm: on["margins"][MARGIN_NAMES.index(nm)] for nm in MARGIN_NAMES}
    assert np.array_equal(out["fuel_kg"], en * out["engine_on_fuel_kg"])
    assert np.array_equal(out["engine_on_fuel_kg"], on["fuel_kg"])
    assert np.array_equal(out["engine_on_torque_max_nm"], margin["engine_torque_max_nm"])
    assert np.array_equal(out["engine_on_speed_min_radps"], margin["engine_speed_min_radps"])
    assert np.array_equal(out["engine_on_speed_max_radps"], margin["engine_speed_max_radps"])
    # the M/G request's margin: the model's margin where the M/G takes it all, < 0 where it blends
    req = out["mg_torque_request_min_nm"]
    mg_min = out["margins"][MARGIN_NAMES.index("mg_torque_min_nm")]
    blends = out["brake_power_w"] > 0
    assert blends.any() and (~blends).any()
    assert np.allclose(req[~blends], mg_min[~blends], rtol=0, atol=1e-9)
    assert (req[blends] < 0).all() and (mg_min[blends] == 0).all()


def test_the_wheel_brake_control_takes_torque_off_the_driveline():
    """Braking b at the wheel is the model at the wheel torque tau_w + b (every output but the
    brake's own margin); without it (every consumer but the NLP) nothing changes."""
    pr = _problem("manhattan_ext_bwd", horizon_steps=80)
    m, inp = pr.model, pr.inputs
    enc = m.encoder
    n = inp.n_steps
    tau_w = inp.v[0]
    b = np.maximum(-tau_w, 0.0) * np.linspace(0, 1, n)
    assert (b > 0).sum() > 5
    X, gear = enc.x(np.full(n, 0.3), 0, 6), np.full(n, 6)
    braked = m.evaluate(X, enc.u(0.0, 0, gear, b), inp.v)
    v2 = inp.v.copy()
    v2[0] = tau_w + b
    shifted = m.evaluate(X, enc.u(0.0, 0, gear), v2)
    for name in ["x_next", "margins"] + [o for o in OUTPUT_NAMES if o != "brake_w_margin_nm"]:
        assert np.array_equal(braked[name], shifted[name]), name
    assert np.array_equal(braked["brake_w_margin_nm"].ravel(), np.maximum(-tau_w, 0.0) - b)
    assert enc.decode_u(enc.u(0.0, 0, gear, b))["brake_w_nm"].tolist() == b.tolist()
    assert (enc.decode_u(enc.u(0.0, 0, gear))["brake_w_nm"] == 0).all()


# ---- layout and build ---------------------------------------------------------------------
@pytest.mark.parametrize("kind, lifted", [("relaxed", False), ("fixed", False), ("relaxed", True)])
def test_layout_packs_and_splits_by_name(kind, lifted):
    m = _problem("manhattan_ext_bwd", horizon_steps=8).model
    lay = horizon_ocp(m, 8, kind, lifted_transients=lifted, compiled_derivatives=False).layout
    every = np.concatenate([lay.w.index(nm).ravel() for nm in lay.w.blocks])
    assert np.array_equal(np.sort(every), np.arange(lay.w.size))  # the blocks tile w
    rng = np.random.default_rng(0)
    vals = {nm: rng.random((b.rows, b.cols)).squeeze(0) if b.rows == 1 else rng.random((b.rows, b.cols))
            for nm, b in lay.w.blocks.items()}
    back = lay.w.split(lay.w.pack(**vals))
    assert all(np.allclose(back[nm], vals[nm], rtol=1e-15) for nm in vals)
    sv = lay.stage_variables()
    assert (sv.index[:, 0] >= -1).all() and sv.index.max() < lay.w.size
    assert ("engine_on" in lay.w) == (kind != "fixed") and ("r_c" in lay.w) == lifted
    with pytest.raises(ValueError, match="missing"):
        lay.w.pack(soc=0.3)


def test_built_once_per_model_horizon_and_options():
    m = _problem(horizon_steps=6).model
    a = horizon_ocp(m, 6, "fixed", compiled_derivatives=False)
    assert horizon_ocp(m, 6, "fixed", compiled_derivatives=False) is a
    assert horizon_ocp(m, 6, "fixed", terminal="linear", compiled_derivatives=False) is not a
    assert horizon_ocp(m, 5, "fixed", compiled_derivatives=False) is not a
    with pytest.raises(InputError, match="terminal"):
        horizon_ocp(m, 6, terminal="soft")
    with pytest.raises(InputError, match="table_nodes"):
        horizon_ocp(m, 6, terminal="table")
    with pytest.raises(InputError, match="v_window"):
        a.solve(m.encoder.x(0.3), np.zeros((3, 5)), Terminal.exact(0.3), fixed=(np.zeros(6), np.ones(6, int)))
    with pytest.raises(InputError, match="kind"):
        a.parameters(m.encoder.x(0.3), np.zeros((3, 6)), Terminal.linear(1.0), fixed=(np.zeros(6), np.ones(6, int)))


@pytest.mark.parametrize("terminal, nodes", [("quadratic", 0), ("table", 4)])
def test_terminal_derivatives_equal_casadi_ad(terminal, nodes):
    pr = _problem("manhattan_ext_bwd", horizon_steps=6)
    m = pr.model
    ocp = horizon_ocp(m, 6, "relaxed", terminal=terminal, table_nodes=nodes)
    rng = np.random.default_rng(4)
    w = rng.uniform(0.1, 0.9, ocp.layout.w.size)
    term = (Terminal.quadratic(0.31, 2e3) if terminal == "quadratic"
            else Terminal.table([0.0, 0.3, 0.5, 1.0], [5.0, 1.0, -2.0, -4.0]))
    p = ocp.parameters(pr.x0(), pr.inputs.window(0, 6), term)
    lam = rng.normal(size=ocp.lbg.size)
    x, pp, f, g = ocp.nlp["x"], ocp.nlp["p"], ocp.nlp["f"], ocp.nlp["g"]
    ref = ca.Function("ref", [x, pp], [f, ca.gradient(f, x), ca.triu(ca.hessian(0.7 * f + ca.dot(ca.SX(lam), g), x)[0])])(w, p)
    d = ocp.derivatives
    got = (*d.grad_f(w, p), d.hess_lag(w, p, 0.7, lam))
    for a, r in zip(got, ref):
        a, r = np.asarray(ca.densify(a)), np.asarray(ca.densify(r))
        assert np.abs(a - r).max() <= 1e-9 * max(1.0, np.abs(r).max())
    # the term is there: the objective moves with the last SoC
    s_end = ocp.layout.w.index("soc")[-1]
    w2 = w.copy()
    w2[s_end] += 0.01
    assert float(d.grad_f(w2, p)[0]) != pytest.approx(float(d.grad_f(w, p)[0]), rel=1e-9)


# ---- solves on a window -------------------------------------------------------------------
_DP = {}


def _dp_window(s=12, H=40):
    """manhattan BWD from step s (it moves from step 12), DP's integers over [s, s + H)."""
    if not _DP:
        pr = _problem(horizon_steps=80)
        _DP["pr"], _DP["dp"] = pr, solve(pr)
    pr, dp = _DP["pr"], _DP["dp"]
    t = dp.trajectory
    m = pr.model
    en, gear = t["engine_on"][s:s + H], t["gear"][s:s + H].astype(int)
    assert en.sum() >= 3  # the engine runs in the window: the terminal term has something to move
    soc_end = t["soc"][s + H] if s + H < t["soc"].size else dp.summary["soc_final"]
    return pr, m.encoder.x(t["soc"][s]), pr.inputs.window(s, H), (en, gear), float(soc_end), t, s, H


def _fixed(build, terminal, s=12, **kw):
    """The fixed-integer OCP of the window, started from DP's controls."""
    pr, x0, v, fixed, _, t, _, H = _dp_window(s)
    ocp = horizon_ocp(pr.model, H, "fixed", terminal=build, **kw)
    start = {"soc": np.append(t["soc"][s + 1:s + H], t["soc"][s + H] if s + H < t["soc"].size else t["soc"][-1]),
             "tau_eR_nm": t["engine_torque_ref_nm"][s:s + H]}
    sol = ocp.solve(x0, v, terminal, start, fixed=fixed)
    assert sol.success, sol.stats["return_status"]
    return sol


@pytest.mark.parametrize("s", [12, 30])
def test_a_window_from_any_start_step_is_solved_from_its_own_state(s):
    """Over steps s .. s+39 with DP's integers, from DP's state at step s to DP's SoC at step
    s + 40 (one build serves both windows): the model, stepped from that state through that
    window with the OCP's controls (its wheel brake too), is the OCP's own trajectory and fuel."""
    from types import SimpleNamespace

    from phev_ocp.results import rollout

    pr, x0, v, (en, gear), soc_end, t, s, H = _dp_window(s)
    sol = _fixed("exact", Terminal.exact(soc_end), s)
    m = pr.model
    U = m.encoder.u(sol.blocks["tau_eR_nm"], en, gear, sol.blocks["brake_w_nm"])
    sim = rollout(m, SimpleNamespace(v=v), x0, U)
    assert np.abs(np.append(sim["x"][0, 1:], sim["x_final"][0]) - sol.blocks["soc"]).max() < 1e-9
    assert sim["fuel_kg"].sum() / FUEL_SCALE == pytest.approx(sol.objective_g, rel=1e-9)
    assert sol.blocks["soc"][-1] == pytest.approx(soc_end, abs=1e-9)
    # DP's own controls are feasible here; IPOPT's local optimum of this non-convex NLP (the
    # fuel map) lies within 0.5 % of them
    assert sol.objective_g == pytest.approx(t["fuel_g"][s:s + H].sum(), rel=5e-3)


def test_each_terminal_form_moves_the_optimum_the_right_way():
    pr, x0, v, fixed, soc_end, *_ = _dp_window()
    exact = _fixed("exact", Terminal.exact(soc_end))
    lam = float(exact.costate_kg_per_soc[-1])
    assert lam > 0  # charge is worth fuel
    # the exact target on a build with another terminal is the same problem
    same = _fixed("linear", Terminal.exact(soc_end))
    assert same.objective_g == pytest.approx(exact.objective_g, rel=1e-9)
    # linear: a higher price of charge ends higher
    ends = [_fixed("linear", Terminal.linear(f * lam)).blocks["soc"][-1] for f in (0.5, 1.0, 1.5)]
    assert ends[0] < ends[1] < ends[2]
    # a value table equal to -lam * SoC is the linear term
    nodes = np.linspace(0.2, 0.4, 5)
    table = _fixed("table", Terminal.table(nodes, -lam * nodes), table_nodes=5)
    lin = _fixed("linear", Terminal.linear(lam))
    assert table.blocks["soc"][-1] == pytest.approx(lin.blocks["soc"][-1], abs=1e-7)
    assert table.objective_g == pytest.approx(lin.objective_g, rel=1e-7)
    # quadratic: a heavier weight ends closer to its target
    target = soc_end + 0.001
    miss = [abs(_fixed("quadratic", Terminal.quadratic(target, w)).blocks["soc"][-1] - target) for w in (1e2, 1e3, 1e5)]
    assert miss[0] > miss[1] > miss[2] and miss[2] < 2e-5


def test_the_full_cycle_relaxed_nlp_is_the_ocp_with_h_equal_n(monkeypatch):
    """``nlp-relaxed`` solves the horizon OCP with H = N on the whole window from step 0, with an
    exact terminal SoC, and reports its optimum."""
    from phev_ocp.ocp.horizon import HorizonOCP

    calls = []
    real = HorizonOCP.solve

    def spy(self, x0, v_window, terminal, *a, **k):
        sol = real(self, x0, v_window, terminal, *a, **k)
        calls.append((self, np.array(v_window), terminal, sol))
        return sol

    monkeypatch.setattr(HorizonOCP, "solve", spy)
    pr = _problem("hdudds_bwd", "ipopt_relaxed", horizon_steps=40)
    r = solve(pr)
    (ocp, v, terminal, sol), = calls
    assert ocp is horizon_ocp(pr.model, 40, "relaxed")  # one build, kept with the model
    assert np.array_equal(v, pr.inputs.window(0, 40)) and terminal == Terminal.exact(pr.soc_final)
    assert r.metadata["objective_fuel_g"] == sol.objective_g and r.metadata["build_s"] == ocp.build_s
    assert r.summary["fuel_l"] == pytest.approx(sol.objective_g * 1e-3 / pr.model.params.engine.fuel_density_kg_per_l)


def test_a_shifted_solution_warm_starts_the_next_window():
    pr, x0, v, fixed, soc_end, t, s, H = _dp_window()
    m = pr.model
    ocp = horizon_ocp(m, H, "relaxed", terminal="linear")
    first = ocp.solve(x0, v, Terminal.linear(4.0))
    assert first.success, first.stats["return_status"]
    nxt = first.shifted(1)
    assert isinstance(nxt, HorizonSolution)
    assert np.array_equal(nxt.blocks["soc"], np.append(first.blocks["soc"][1:], first.blocks["soc"][-1]))
    assert np.array_equal(nxt.blocks["gear_w"][:, :-1], first.blocks["gear_w"][:, 1:])
    x1 = m.encoder.x(first.blocks["soc"][0])
    opts = {"ipopt": {"print_level": 0, "sb": "yes", "warm_start_init_point": "yes"}, "print_time": False}
    second = ocp.solve(x1, pr.inputs.window(s + 1, H), Terminal.linear(4.0), nxt, options=opts)
    assert second.success, second.stats["return_status"]
    assert second.stats["iter_count"] < first.stats["iter_count"]
