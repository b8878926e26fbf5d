"""RB+ECMS family: the Controller protocol over the registry, RB rules, GSD factor and timer,
ECMS argmin against an independent evaluation, the EXT-without-transients == BWD identity, and
closed loops through the CLI."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from phev_ocp.cli import main
from phev_ocp.controllers.base import Action, Controller, Preview, State
from phev_ocp.controllers.candidates import candidate_grid, grid_modes
from phev_ocp.controllers.ecms import RbEcms, RbEcmsExt, RbEcmsGsd, apply_discount, gsd_discount
from phev_ocp.controllers.rule_based import (RuleBasedParams, battery_power_demand, engine_request,
                                             propulsion_demand)
from phev_ocp.errors import InputError
from phev_ocp.models import build_model
from phev_ocp.params import load_params

RB = RuleBasedParams(p_on_w=80e3, p_off_w=30e3, k_soc_w=736e3, delta_soc=0.02)


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def rb_ecms(params):
    return RbEcms(params=params)


def _v(speed_kmh, tau_w, accel=0.0, rw=0.481):
    w = speed_kmh / 3.6 / rw
    return np.array([tau_w, w, w - accel / rw])


def _pv(v, k=0, time_s=0.0):
    """A one-step preview of the column ``v``."""
    return Preview(k=k, time_s=time_s, v=np.asarray(v, float).reshape(3, 1))


# ---- the protocol --------------------------------------------------------------------------
def test_every_registered_controller_implements_the_protocol(params):
    from phev_ocp.registry import CONTROLLERS, load_plugins

    load_plugins()
    assert len(CONTROLLERS.names()) >= 4
    for name in CONTROLLERS.names():
        ctrl = CONTROLLERS.get(name)(params=params)
        assert isinstance(ctrl, Controller), name
        assert ctrl.name == name
        assert isinstance(ctrl.horizon, int) and ctrl.horizon >= 1
        assert ctrl.dt_s == ctrl.model.dt_s


def test_the_protocol_check_can_fail():
    class NoReset:
        name, horizon, dt_s = "x", 1, 1.0

        def step(self, state, preview):
            return Action(0.0, 0, 1)

    assert not isinstance(NoReset(), Controller)


def test_grid_columns_follow_the_mode_conventions(rb_ecms):
    """Engine off per gear first, then engine on per gear and torque level (models.modes)."""
    g = rb_ecms.grid
    n, L = rb_ecms.n, g.n_levels
    assert g.n_columns == n + n * L
    np.testing.assert_array_equal(g.engine_on[g.engine_off], 0)
    np.testing.assert_array_equal(g.gear[g.engine_off], np.arange(1, n + 1))
    np.testing.assert_array_equal(g.engine_on[g.engine_on_columns], 1)
    np.testing.assert_array_equal(g.gear[g.engine_on_columns], np.repeat(np.arange(1, n + 1), L))
    en, gear, level = grid_modes(n, g.n_side)
    np.testing.assert_array_equal(level[g.engine_on_columns][:L], np.arange(-g.n_side, g.n_side + 1))
    assert candidate_grid(rb_ecms.model, g.n_side) is g  # built once per model


# ---- RB rules -------------------------------------------------------------------------------
def test_rb_parameters_come_from_appendix_a(params):
    rb = RuleBasedParams.from_params(params)
    assert (rb.p_on_w, rb.p_off_w, rb.k_soc_w, rb.delta_soc) == (80e3, 30e3, 736e3, 0.02)


def test_soc_controller_is_proportional():
    assert battery_power_demand(RB, 0.0) == 0.0
    assert battery_power_demand(RB, 0.01) == pytest.approx(7360.0)
    assert battery_power_demand(RB, -0.05) == pytest.approx(-36800.0)
    assert battery_power_demand(RB, 0.05, max_abs_error=0.02) == pytest.approx(14720.0)


def test_start_stop_hysteresis():
    assert engine_request(RB, 80_001.0, 0) == 1
    assert engine_request(RB, 80_000.0, 0) == 0          # not strictly above P_on
    assert engine_request(RB, 50_000.0, 0) == 0          # inside the band: keep
    assert engine_request(RB, 50_000.0, 1) == 1
    assert engine_request(RB, 30_000.0, 1) == 0          # P_e* <= P_off switches off
    assert engine_request(RB, 30_001.0, 1) == 1
    assert engine_request(RB, -1e5, 0, electric_feasible=False) == 1  # the exception


def test_propulsion_demand_takes_best_usable_gear():
    pd = np.array([5e4, 4e4, 3e4, 3.5e4])
    assert propulsion_demand(pd, np.array([True, True, False, True]), 1) == 3.5e4
    assert propulsion_demand(pd, np.zeros(4, bool), 2) == 4e4


def test_demand_includes_transmission_loss_from_model(rb_ecms, params):
    """P_d per gear equals tau_is * omega_MG of an independent model evaluation (eq. 3)."""
    m = build_model("bwd", params)
    v = _v(40.0, 4000.0)
    c = rb_ecms.evaluate(State(soc=0.3), _pv(v))
    n = m.n_gears
    u = np.stack([m.u_vector(0.0, 0.0, g) for g in range(1, n + 1)], axis=1)
    ref = m.evaluate(np.full((1, n), 0.3), u, np.tile(v[:, None], (1, n)))
    expect = ref["tau_is_nm"].ravel() * ref["omega_mg_radps"].ravel()
    np.testing.assert_allclose(c["p_d_w"], expect, rtol=1e-12)
    assert np.all(expect > v[0] * v[1])  # losses are positive in traction


def test_engine_kept_on_when_mg_cannot_deliver(rb_ecms):
    """Hill-start-like demand: P_e* inside the hysteresis band with the engine off before, so
    the plain rules say 'off', but no gear lets the M/G alone deliver it."""
    st = State(soc=0.35, engine_on_prev=0, gear_prev=1)
    pv = _pv(_v(2.0, 85000.0))
    opts = dict(rb_ecms.options, soc_reference=0.30)  # e = -0.05 -> P_batt* = -36.8 kW
    ctrl = RbEcms(params=rb_ecms.params, options=opts, model=rb_ecms.model)
    c = ctrl.evaluate(st, pv)
    assert RB.p_off_w < c["p_e_star_w"] <= RB.p_on_w
    assert engine_request(ctrl.rb, c["p_e_star_w"], 0) == 0
    assert not c["feasible"][:ctrl.n].any()
    a = ctrl.step(st, pv)
    assert a.engine_on == 1 and a.mode == "ecms"


def test_engine_on_off_follow_hysteresis_in_controller(rb_ecms):
    st = State(soc=0.30, engine_on_prev=0, gear_prev=8)
    assert rb_ecms.step(st, _pv(_v(50.0, 700.0))).engine_on == 0    # ~20 kW
    hi = rb_ecms.step(st, _pv(_v(50.0, 7000.0)))                      # ~200 kW
    assert hi.engine_on == 1
    mid = _pv(_v(50.0, 1500.0))                                       # ~45 kW: band
    assert rb_ecms.step(st, mid).engine_on == 0
    assert rb_ecms.step(State(0.30, 1, 8), mid).engine_on == 1


# ---- GSD --------------------------------------------------------------------------------------
def test_gsd_discount_eq11():
    assert gsd_discount(0.0, True, 5.0) == pytest.approx(0.6)
    assert gsd_discount(2.5, True, 5.0) == pytest.approx(0.8)
    assert gsd_discount(4.0, True, 10.0, r0=0.5) == pytest.approx(0.7)
    assert gsd_discount(5.0, True, 5.0) == 1.0
    assert gsd_discount(1.0, False, 5.0) == 1.0
    assert gsd_discount(math.inf, True, 5.0) == 1.0
    c = np.array([2.0, -2.0])
    np.testing.assert_allclose(apply_discount(c, np.array([0.6, 0.6]), "literal"), [1.2, -1.2])
    np.testing.assert_allclose(apply_discount(c, np.array([0.6, 0.6])), [1.2, -2.8])


def test_gsd_keeps_gear_that_plain_ecms_leaves(params):
    """With a fresh shift, r_f = 0.6 must make the current gear win where it was second best."""
    plain = RbEcms(params=params)
    gsd = RbEcmsGsd(params=params, options={"t_th_s": 5.0}, model=plain.model)
    pv = _pv(_v(45.0, 6000.0), k=10, time_s=10.0)
    best = plain.step(State(0.30, 1, 9), pv)
    other = next(g for g in range(12, 0, -1) if g != best.gear and
                 plain.evaluate(State(0.30, 1, g), pv)["feasible"][
                     np.flatnonzero((plain.grid.gear == g) & (plain.grid.engine_on == 1))].any())
    st = State(0.30, 1, other)
    gsd.reset(st)
    gsd.last_shift_s = 10.0  # the controller shifted into `other` at the start of this step
    assert gsd.step(st, pv).gear == other
    gsd.reset(st)            # no shift yet: nothing to hold
    assert gsd.step(st, pv).gear == best.gear


def test_gsd_timer_is_the_controllers_own_state(params):
    """A step that shifts starts the timer; a step in the same gear keeps it; reset clears it."""
    gsd = RbEcmsGsd(params=params)
    assert gsd.last_shift_s == -math.inf
    pv = _pv(_v(45.0, 6000.0), k=3, time_s=3.0)
    a = gsd.step(State(0.30, 1, 1), pv)
    assert a.gear != 1 and gsd.last_shift_s == 3.0
    assert gsd.time_since_shift(_pv(_v(45.0, 6000.0), k=5, time_s=5.0)) == 2.0
    held = gsd.step(State(0.30, 1, a.gear), _pv(_v(45.0, 6000.0), k=4, time_s=4.0))
    assert held.gear == a.gear and gsd.last_shift_s == 3.0
    gsd.reset(State(0.30, 1, a.gear))
    assert gsd.last_shift_s == -math.inf


# ---- ECMS argmin -------------------------------------------------------------------------
def _eq8_independent(model, params, cols_u, x, v):
    """Eq. 8 on the given candidate controls, from model.step and the battery Function only."""
    n = cols_u.shape[1]
    res = model.evaluate(np.tile(x[:, None], (1, n)), cols_u, np.tile(v[:, None], (1, n)))
    p_b = res["p_batt_w"].ravel()
    bat = model.battery.map(n)(np.full(n, x[0]), p_b)
    current, u_oc = np.asarray(bat[1]).ravel(), np.asarray(bat[2]).ravel()
    a_ek = params.engine.mean_bsfc_g_per_kwh * 1e-3 / 3.6e6
    m_batt = np.empty(n)
    for i in range(n):
        if p_b[i] > 0:
            eta_d = p_b[i] / (u_oc[i] * current[i])
            m_batt[i] = a_ek * p_b[i] / eta_d
        else:
            eta_c = (u_oc[i] * current[i]) / p_b[i] if abs(p_b[i]) > 1e-9 else 1.0
            m_batt[i] = a_ek * eta_c * p_b[i]
    cost = res["fuel_kg"].ravel() / model.dt_s + m_batt
    feas = np.all(res["margins"] >= -1e-6, axis=0)
    return cost, feas, res


@pytest.mark.parametrize("kind,soc,speed,tau_w,en_prev,g_prev", [
    ("bwd", 0.30, 50.0, 7000.0, 1, 9),
    ("bwd", 0.27, 30.0, 5000.0, 1, 7),   # SoC error -> narrower window
    ("ext-bwd", 0.30, 50.0, 4000.0, 0, 11),  # engine start: r_c and e_on in the cost
    ("ext-bwd", 0.31, 65.0, 6000.0, 1, 12),
])
def test_ecms_picks_minimum_of_eq8(params, kind, soc, speed, tau_w, en_prev, g_prev):
    ctrl = (RbEcms if kind == "bwd" else RbEcmsExt)(params=params)
    st = State(soc, en_prev, g_prev)
    pv = _pv(_v(speed, tau_w, accel=0.3))
    c = ctrl.evaluate(st, pv)
    a = ctrl.step(st, pv)
    assert a.engine_on == 1
    on = np.flatnonzero(c["engine_on"] == 1)
    m = ctrl.model
    U = np.stack([m.u_vector(c["tau_eR_nm"][j], 1.0, int(c["gear"][j])) for j in on], axis=1)
    cost, feas, _ = _eq8_independent(m, params, U, ctrl.state_vector(st), pv.current)
    assert feas.any()
    j = int(np.argmin(np.where(feas, cost, np.inf)))
    assert (a.gear, a.tau_eR_nm) == (int(c["gear"][on[j]]), pytest.approx(c["tau_eR_nm"][on[j]]))
    assert a.cost == pytest.approx(cost[j], rel=1e-9)


def test_electric_gear_is_eq9_argmin(params, rb_ecms):
    m = rb_ecms.model
    st = State(0.30, 0, 6)
    pv = _pv(_v(30.0, 1500.0))
    a = rb_ecms.step(st, pv)
    assert a.engine_on == 0 and a.tau_eR_nm == 0.0
    n = m.n_gears
    U = np.stack([m.u_vector(0.0, 0.0, g) for g in range(1, n + 1)], axis=1)
    res = m.evaluate(np.full((1, n), 0.3), U, np.tile(pv.v, (1, n)))
    cost = res["p_batt_w"].ravel() + res["p_batt_loss_w"].ravel()
    feas = np.all(res["margins"] >= -1e-6, axis=0)
    assert a.gear == int(np.argmin(np.where(feas, cost, np.inf))) + 1


def test_weighting_opens_and_closes_torque_window(rb_ecms, params):
    """e = 0: levels span [P_off/omega, tau_max]; |e| large: every level is tau* = P_e*/omega."""
    m = rb_ecms.model
    pv = _pv(_v(50.0, 7000.0))
    g = 10
    cols = np.flatnonzero((rb_ecms.grid.gear == g) & (rb_ecms.grid.engine_on == 1))
    wide = rb_ecms.evaluate(State(0.30), pv)
    omega = wide["omega_mg_radps"][g - 1]
    tmax = float(m.components.engine_max_torque(omega))
    assert wide["w"] == 1.0
    assert wide["tau_eR_nm"][cols].max() == pytest.approx(tmax)
    assert wide["tau_eR_nm"][cols].min() == pytest.approx(params.control.p_off_w / omega)
    narrow = rb_ecms.evaluate(State(0.22), pv)   # e = 0.08 = 4 Delta_SoC
    assert narrow["w"] < 1e-6
    tau_is = float(m.evaluate(m.x_vector(0.22), m.u_vector(0, 0, g), pv.current)["tau_is_nm"][0, 0])
    tau_star = min(max((tau_is * omega + 736e3 * 0.08) / omega, 30e3 / omega), tmax)
    np.testing.assert_allclose(narrow["tau_eR_nm"][cols], tau_star, rtol=1e-6)


def test_unknown_option_is_rejected(params):
    with pytest.raises(InputError, match="bogus"):
        RbEcms(params=params, options={"bogus": 1})
    with pytest.raises(InputError, match="t_th_s"):
        RbEcmsGsd(params=params, options={"t_th_s": -1.0})
    with pytest.raises(InputError, match="t_th_s"):
        RbEcms(params=params, options={"t_th_s": 3.0})  # GSD option on the plain variant
    with pytest.raises(InputError, match="rc_scale"):
        RbEcms(params=params, options={"model_p": {"rc_scale": 0.0}})  # BWD has no r_c


# ---- EXT without transients == BWD ---------------------------------------------------------
@pytest.mark.parametrize("m_add_flag, scales", [
    (0, ("rc_scale", "dyn_loss_scale")),
    # with eq. 30 on, its engine part is the third transient scale
    (1, ("rc_scale", "dyn_loss_scale", "engine_inertia_scale")),
])
def test_ext_without_transients_equals_bwd(tmp_path, m_add_flag, scales):
    from phev_ocp.cycles import load_cycle
    from phev_ocp.models.inputs import external_inputs
    from phev_ocp.plants.backward import BackwardPlant
    from phev_ocp.closed_loop import simulate

    prm = load_params(overrides={"transient.include_m_add_flag": m_add_flag})
    model = build_model("bwd", prm)
    cyc = _short_cycle(tmp_path, 200)
    plant = BackwardPlant(model, external_inputs(model, load_cycle(cyc)))
    x0 = State(0.3)
    r_bwd = simulate(RbEcms(params=prm, model=model), plant, x0)
    ext = RbEcmsExt(params=prm, options={"model_p": {s: 0.0 for s in scales}})
    r_ext = simulate(ext, plant, x0)
    assert r_bwd.summary["n_engine_on"] > 0 and r_bwd.summary["n_gear_shifts"] > 3
    for col in ("gear", "engine_on"):
        np.testing.assert_array_equal(r_ext.trajectory[col], r_bwd.trajectory[col])
    np.testing.assert_allclose(r_ext.trajectory["engine_torque_ref_nm"],
                               r_bwd.trajectory["engine_torque_ref_nm"], rtol=1e-9, atol=1e-6)
    # ... and with the transient terms on, the decisions differ
    r_on = simulate(RbEcmsExt(params=prm), plant, x0)
    assert not np.array_equal(r_on.trajectory["gear"], r_bwd.trajectory["gear"])


# ---- closed loop through the CLI -----------------------------------------------------------
def _short_cycle(tmp_path, seconds):
    from phev_ocp.cycles import BUILTIN_CYCLES

    lines = BUILTIN_CYCLES["manhattan"].read_text().splitlines()
    path = tmp_path / f"manhattan_{seconds}s.csv"
    path.write_text("\n".join(lines[: seconds + 2]) + "\n")
    return path


@pytest.mark.parametrize("strategy", ["rb-ecms", "rb-ecms-gsd", "rb-ecms-ext"])
def test_simulate_cli(tmp_path, strategy):
    cyc = _short_cycle(tmp_path, 200)
    out = tmp_path / strategy
    rc = main(["--quiet", "simulate", "--strategy", strategy, "--model", "ext-bwd", "--cycle", str(cyc),
               "--out", str(out), "--no-plots"])
    d = json.loads((out / "result.json").read_text())
    assert rc == 0 and d["status"] == "ok", d.get("message")  # feasible by construction (issue 24)
    assert d["method"] == strategy and d["model"] == "ext-bwd" and d["n_steps"] == 200
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    for col in ("time_s", "soc", "gear", "engine_on", "fuel_g", "p_dyn_loss_kw", "r_c"):
        assert col in header
    assert d["fuel_l"] > 0 and 0.2 < d["soc_final"] < 0.4


def test_simulate_fuel_correction(tmp_path):
    cyc = _short_cycle(tmp_path, 200)
    out = tmp_path / "corr"
    main(["--quiet", "simulate", "--strategy", "rb-ecms", "--model", "bwd", "--cycle", str(cyc),
          "--out", str(out), "--no-plots", "--set", "fuel_correction=true",
          "--set", "fuel_correction_offsets=[-0.03, 0.0, 0.03]"])
    d = json.loads((out / "result.json").read_text())
    pts = d["fuel_corr_points"]
    assert len(pts) == 3
    # a higher SoC reference charges more and burns more: the slope is positive, Delta_V_f < 0
    assert pts[0]["fuel_l"] < pts[2]["fuel_l"] and pts[0]["soc_final"] < pts[2]["soc_final"]
    assert d["fuel_corr_delta_v_f_l"] < 0
    assert "fuel_corr_l" in d


def test_bad_strategy_exit_code_2(tmp_path, capsys):
    rc = main(["simulate", "--strategy", "nope", "--cycle", "manhattan", "--out", str(tmp_path / "x")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "rb-ecms" in err and "rb-ecms-ext" in err and err.count("\n") == 1
    rc = main(["simulate", "--strategy", "rb-ecms", "--cycle", "manhattan", "--out", str(tmp_path / "y"),
               "--set", "bogus=1"])
    assert rc == 2 and "bogus" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


# ---- ECMS with the DP costate --------------------------------------------------------------
def test_ecms_dp_lambda_from_dp():
    from phev_ocp.controllers.ecms import EcmsDpLambda
    from phev_ocp.plants.backward import BackwardPlant
    from phev_ocp.problem import load_problem
    from phev_ocp.registry import SOLVERS, load_plugins
    from phev_ocp.closed_loop import simulate

    load_plugins()
    assert "dp" in SOLVERS
    prob = load_problem("problems/manhattan_bwd.yaml", {"solver": "dp_fast", "horizon_steps": 80})
    ctrl, dres = EcmsDpLambda.from_problem(prob, {"lambda_at": "state"})
    assert dres.ok and ctrl is not None
    lam = ctrl.lambda_kg
    assert lam.size == prob.n_steps and np.all(np.isfinite(lam))
    # stored charge saves fuel later: the cost-to-go falls with SoC along most of the path
    assert np.mean(lam < 0) > 0.8
    # ~ -A_ek * (battery energy per unit SoC) in magnitude: 195 g/kWh * 19 kWh = 3.7 kg
    assert 1.0 < -np.median(lam) < 10.0
    r = simulate(ctrl, BackwardPlant(prob.model, prob.inputs), prob.model.encoder.state_of(prob.x0()))
    assert r.method == "ecms-dp-lambda" and r.summary["n_steps"] == prob.n_steps
    assert set(r.trajectory) == set(dres.trajectory)
