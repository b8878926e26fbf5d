"""Lifted mode transitions of EXT-BWD's relaxation (phev_ocp.methods.nlp_transitions)."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from phev_ocp.methods.nlp_modes import mode_table
from phev_ocp.methods.nlp_transitions import (engine_must_run, lift_x0_mode, live_modes, speed_rows_needed, transition_lift,
                                              transition_pairs, with_lifted_transitions)
from phev_ocp.models.signature import TRANSIENT_SCALES
from phev_ocp.ocp.horizon import (ENGINE_SPEED_ROW_SLACK_RADPS, FUEL_SCALE, MARGIN_SCALES, NLP_MARGINS, Terminal,
                                  horizon_ocp)
from phev_ocp.problem import load_problem, solve
from phev_ocp.results import controls_matrix, rollout


def _problem(solver, n, name="hdudds_ext_bwd", **sets):
    return load_problem(f"problems/{name}.yaml", {"solver": solver, "horizon_steps": n, **sets})


def _random_sequence(valid, standstill, x0_mode, rng):
    """A random mode sequence through the mask that the standstill rule allows."""
    _, ng, n = valid.shape
    flat = valid.reshape(2 * ng, n)
    modes, prev = [], x0_mode
    for k in range(n):
        options = np.flatnonzero(flat[:, k])
        if standstill[k] and k + 1 < n and standstill[k + 1]:
            options = options[options % ng == prev % ng]
        prev = int(rng.choice(options))
        modes.append(prev)
    return np.array(modes)


@given(st.data())
@settings(max_examples=60, deadline=None)
def test_every_allowed_sequence_has_its_pairs_and_pairs_join_masked_modes(data):
    ng = 3
    n = data.draw(st.integers(1, 8))
    bits = data.draw(st.lists(st.booleans(), min_size=2 * ng * n, max_size=2 * ng * n))
    valid = np.array(bits).reshape(2, ng, n)
    valid[0, 0] = True  # some mode is always usable: engine off in gear 1, like at standstill
    standstill = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    valid[0][:, standstill] = True  # at rest every gear can be engaged with the engine off
    x0_mode = data.draw(st.integers(0, 2 * ng - 1))
    k, prev, cur = transition_pairs(valid, standstill, x0_mode)
    flat = valid.reshape(2 * ng, n)
    assert flat[cur, k].all()
    assert np.all(np.where(k == 0, prev == x0_mode, flat[prev, np.maximum(k - 1, 0)]))
    seq = _random_sequence(valid, standstill, x0_mode, np.random.default_rng(data.draw(st.integers(0, 99))))
    before = np.concatenate([[x0_mode], seq[:-1]])
    pairs = set(zip(k.tolist(), prev.tolist(), cur.tolist()))
    assert all((s, before[s], seq[s]) in pairs for s in range(n))


def _lifted(pr, kink_width=0.0, entropy_weight_g=0.0):
    m, inp = pr.model, pr.inputs
    n = inp.n_steps
    table = mode_table(m, inp.v, pr.soc_initial)
    b = horizon_ocp(m, n, "relaxed", lifted_transients=True, kink_width=kink_width)
    lift = transition_lift(m, inp.v, table.valid, pr.x0(), b.layout, m.default_p())
    return m, inp, n, table, b, lift, with_lifted_transitions(b, lift, entropy_weight_g)


def _params(b, pr, table, speed_rows=None):
    n = pr.inputs.n_steps
    return b.parameters(pr.x0(), pr.inputs.v, Terminal.exact(pr.soc_final),
                        engine_max_torque_nm=table.engine_max_torque_nm,
                        speed_rows=np.ones(n) if speed_rows is None else speed_rows)


def test_lifted_nlp_equals_the_full_model_at_one_hot_points():
    """Along an integer mode sequence with its pair weights, the lifted relaxation's fuel and SoC
    dynamics are the model's own, transients included, and every lifted row holds."""
    pr = _problem("ipopt_relaxed", 45)  # hdudds: standstill for ~24 steps, then launch and shifts
    m, inp, n, table, b, lift, bb = _lifted(pr)
    x0 = pr.x0()
    from phev_ocp.methods.nlp_transitions import _standstill
    rng = np.random.default_rng(4)
    modes = _random_sequence(table.valid, _standstill(inp.v), lift_x0_mode(m, x0), rng)
    en, gear = modes // m.n_gears, modes % m.n_gears + 1
    tau = en * rng.uniform(50, 500, n)
    U = controls_matrix(m, tau, en, gear)
    sim = rollout(m, inp, x0, U)
    assert np.abs(sim["p_dyn_loss_w"]).max() > 0 and np.abs(sim["r_c"]).max() > 0  # transients occur
    lay = b.layout
    gw = m.encoder.decode_u(U)["gear_weights"]
    soc_end = np.append(sim["x"][0, 1:], sim["x_final"][0])
    w = lay.w.pack(soc=soc_end, tau_eR_nm=tau, brake_w_nm=0.0, engine_on=en, gear_w=gw,
                   r_c=sim["r_c"].ravel(), tau_transient_nm=sim["tau_transient_nm"].ravel())
    z = lift.weights_of_sequence(en, gear, lift_x0_mode(m, x0))
    assert z.sum() == n  # every step's pair exists
    # the standstill rule keeps only gear-keeping pairs there because every gear costs the same
    # and nothing is transient: check that on the model at this cycle's standstill steps
    still = np.flatnonzero(_standstill(inp.v))
    cols = np.repeat(still, m.n_gears)
    gears = np.tile(np.arange(1, m.n_gears + 1), still.size)
    xs = m.encoder.x(0.3, 0, gears[::-1])  # every previous gear too
    at_rest = m.evaluate(xs, controls_matrix(m, np.zeros(cols.size), np.zeros(cols.size), gears),
                         inp.v[:, cols])
    assert still.size > 10
    assert np.ptp(at_rest["p_batt_w"]) == 0 and np.abs(at_rest["tau_transient_nm"]).max() == 0
    p = _params(b, pr, table)
    fg = ca.Function("fg", [bb.nlp["x"], bb.nlp["p"]], [bb.nlp["f"], bb.nlp["g"]])
    f, g = (np.asarray(a).ravel() for a in fg(np.concatenate([w, z]), p))
    assert f[0] * FUEL_SCALE == pytest.approx(sim["fuel_kg"].sum(), rel=1e-9)
    ns = b.n_stage_rows
    assert np.abs(g[:ns][0::b.m_per]).max() < 1e-8  # the model's SoC solves the dynamics
    assert np.abs(g[ns:]).max() < 1e-12  # marginals and transient definitions
    # every margin row (the full-load row is convexified over gears) is the model's own NLP's
    plain = horizon_ocp(m, n, "relaxed")
    wp = plain.layout.w.pack(soc=soc_end, tau_eR_nm=tau, brake_w_nm=0.0, engine_on=en, gear_w=gw)
    gp = np.asarray(ca.Function("g", [plain.nlp["x"], plain.nlp["p"]], [plain.nlp["g"]])(
        wp, plain.parameters(x0, inp.v, Terminal.exact(pr.soc_final)))).ravel()
    speed = [1 + NLP_MARGINS.index(nm) for nm in ("engine_speed_min_radps", "engine_speed_max_radps")]
    # the lifted engine-speed rows carry the slack (1 - en): exact at en = 1, strictly positive
    # (inactive) at en = 0, where the model's row is 0
    expected = gp.reshape(n, -1).copy()
    assert (en == 0).any() and (en == 1).any()
    expected[np.ix_(en == 0, speed)] += ENGINE_SPEED_ROW_SLACK_RADPS / MARGIN_SCALES["engine_speed_min_radps"]
    assert np.abs(g[:ns] - expected.ravel()).max() < 1e-9
    assert lift.live[en, gear - 1, np.arange(n)].all()
    # where the engine-speed rows are switched off they are the inactive constant 1 (scaled)
    need = speed_rows_needed(lift.live)
    assert 0 < need.sum() < n
    p_off = _params(b, pr, table, need)
    g_off = np.asarray(fg(np.concatenate([w, z]), p_off)[1]).ravel()[:ns].reshape(n, -1)
    assert np.array_equal(g_off[~need][:, speed], np.ones(((~need).sum(), 2)))
    assert np.abs(g_off[need] - expected[need]).max() < 1e-9
    other = np.setdiff1d(np.arange(g_off.shape[1]), speed)
    assert np.abs(g_off[:, other] - gp.reshape(n, -1)[:, other]).max() < 1e-9
    # the pair entropy term is 0 at every one-hot point: the objective is still the model's fuel
    ent = with_lifted_transitions(b, lift, entropy_weight_g=0.1)
    f_ent = ca.Function("f", [ent.nlp["x"], ent.nlp["p"]], [ent.nlp["f"]])(np.concatenate([w, z]), p)
    assert float(f_ent) * FUEL_SCALE == pytest.approx(sim["fuel_kg"].sum(), rel=1e-12)
    # the same point with the transients dropped is a different (cheaper) problem: the
    # comparison above does see them
    names = [q[0] for q in m.signature.p]
    sim0 = rollout(m, inp, x0, U, p=np.where(np.isin(names, TRANSIENT_SCALES), 0.0, m.default_p()))
    assert sim0["fuel_kg"].sum() != pytest.approx(sim["fuel_kg"].sum(), rel=1e-6)


def test_lifted_rows_are_linearly_independent():
    """The lifted rows and the gear-sum rows have full row rank over the variables the bounds leave
    free (IPOPT removes fixed ones).  Manhattan's first 80 steps have a step where the engine
    must run: with an engine-status row there (and the next step's engine out-row) the rows
    had rank 1522 of 1524 and IPOPT's multipliers drifted to 1e9 (docs/nlp.md, "Fifth pass")."""
    import scipy.sparse as sps

    pr = _problem("ipopt_relaxed", 80, name="manhattan_ext_bwd")
    m, inp, n, table, b, lift, bb = _lifted(pr)
    cols = {name: b.layout.w.index(name) for name in ("engine_on", "gear_w", "r_c", "tau_transient_nm")}
    live = lift.live
    must = engine_must_run(live)
    assert must.any() and not engine_must_run(np.zeros_like(live)).any()
    fixed = np.zeros(lift.rows.shape[1], dtype=bool)
    fixed[cols["engine_on"][~live[1].any(axis=0) | must]] = True
    fixed[cols["gear_w"][~live.any(axis=0)]] = True
    lo, hi = lift.transient_bounds(n)
    fixed[cols["r_c"][lo["r_c"] == hi["r_c"]]] = True
    fixed[cols["tau_transient_nm"][lo["tau_transient_nm"] == hi["tau_transient_nm"]]] = True
    gear_sum = sps.csr_matrix((np.ones(n * m.n_gears), (np.repeat(np.arange(n), m.n_gears), cols["gear_w"].T.ravel())),
                              shape=(n, lift.rows.shape[1]))
    rows = sps.vstack([lift.rows, gear_sum]).tocsc()[:, ~fixed].toarray()
    rows = rows[np.abs(rows).sum(axis=1) > 0]
    assert np.linalg.matrix_rank(rows) == rows.shape[0]


@pytest.mark.parametrize("kink_width, entropy_weight_g", [(0.0, 0.0), (0.02, 1e-3)])
def test_lifted_derivatives_equal_casadi_ad(kink_width, entropy_weight_g):
    """The compiled stage derivatives (with rounded corners and the pair entropy too) are those
    of CasADi's AD on the NLP's own expression graph."""
    pr = _problem("ipopt_relaxed", 30)
    m, inp, n, table, b, lift, bb = _lifted(pr, kink_width, entropy_weight_g)
    rng = np.random.default_rng(5)
    nx = bb.nlp["x"].size1()
    w = rng.uniform(0.05, 0.9, nx)
    p = _params(b, pr, table)
    lam_g = rng.normal(size=bb.lbg.size)
    x, pp = bb.nlp["x"], bb.nlp["p"]
    lag = 0.7 * bb.nlp["f"] + ca.dot(ca.SX(lam_g), bb.nlp["g"])
    ref = ca.Function("ref", [x, pp], [ca.gradient(bb.nlp["f"], x), ca.jacobian(bb.nlp["g"], x),
                                       ca.triu(ca.hessian(lag, x)[0])])(w, p)
    d = bb.derivatives
    got = (d.grad_f(w, p)[1], d.jac_g(w, p)[1], d.hess_lag(w, p, 0.7, lam_g))
    for a, r in zip(got, ref):
        a, r = np.asarray(ca.densify(a)), np.asarray(ca.densify(r))
        assert a.shape == r.shape
        assert np.abs(a - r).max() <= 1e-9 * max(1.0, np.abs(r).max())
    # IPOPT reads the gradient as dense: a sparse output would leave pair entries unwritten
    assert d.grad_f.sparsity_out(1).is_dense()


def test_lifted_relaxation_converges_below_dp_and_above_the_dropped_one():
    n = 60
    dp = solve(_problem("dp_paper", n, **{"solver.soc_levels": 1001}))
    assert dp.status == "ok"
    socf = dp.summary["soc_final"]
    # DP's solution is feasible, so the pruning of pairs without a feasible point keeps its pairs
    pr = _problem("ipopt_relaxed", n)
    m, inp = pr.model, pr.inputs
    table = mode_table(m, inp.v, pr.soc_initial)
    lay = horizon_ocp(m, n, "relaxed", lifted_transients=True).layout
    pruned = transition_lift(m, inp.v, table.valid, pr.x0(), lay, m.default_p(), table.engine_max_torque_nm)
    full = transition_lift(m, inp.v, table.valid, pr.x0(), lay, m.default_p())
    assert pruned.n_pairs < full.n_pairs
    z = pruned.weights_of_sequence(dp.trajectory["engine_on"], dp.trajectory["gear"], lift_x0_mode(m, pr.x0()))
    assert z.sum() == n
    lifted = solve(_problem("ipopt_relaxed", n, soc_final=socf, **{"solver.warm_start": "dp",
                                                                    "solver.relaxed_transients": "lifted"}))
    assert lifted.status == "ok", lifted.message
    assert lifted.metadata["relaxed_transients"] == "lifted"
    assert lifted.metadata["transients_dropped"] is False
    assert lifted.metadata["lifted_pairs"] > n
    # the pair entropy lowers the value between integer points, never below its floor
    assert lifted.metadata["lift_entropy_floor_g"] <= lifted.metadata["lift_entropy_term_g"] <= 0.0
    dropped = solve(_problem("ipopt_relaxed", n, soc_final=socf, **{"solver.warm_start": "dp",
                                                                     "solver.relaxed_transients": "dropped"}))
    assert dropped.status == "ok", dropped.message
    # a bound on the full model, and one that sees what starts and shifts cost
    assert dropped.summary["fuel_l"] < lifted.summary["fuel_l"] < dp.summary["fuel_l"]
    # the integer recovery runs on the lifted relaxation's costate
    rounded = solve(_problem("nlp_rounded", n, soc_final=socf, **{"solver.warm_start": "dp",
                                                                  "solver.relaxed_transients": "lifted"}))
    assert rounded.status == "ok", rounded.message
    assert rounded.metadata["rounding"]["price_source"] == "relaxed NLP multipliers"
    assert set(np.unique(rounded.trajectory["engine_on"])) <= {0.0, 1.0}
    assert dp.summary["fuel_l"] * 0.99 <= rounded.summary["fuel_l"] <= dp.summary["fuel_l"] * 1.03


@given(st.data())
@settings(max_examples=60, deadline=None)
def test_live_modes_are_the_modes_on_a_sequence_through_the_pairs(data):
    ng = 2
    n = data.draw(st.integers(1, 7))
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=2 * ng * n, max_size=2 * ng * n))).reshape(2, ng, n)
    x0_mode = data.draw(st.integers(0, 2 * ng - 1))
    k, pm, cm = transition_pairs(valid, np.zeros(n, dtype=bool), x0_mode)
    drop = np.array(data.draw(st.lists(st.booleans(), min_size=k.size, max_size=k.size)), dtype=bool)
    k, pm, cm = k[~drop], pm[~drop], cm[~drop]  # pairs that failed the feasibility test
    live, keep = live_modes(valid, k, pm, cm)
    flat, lf = valid.reshape(2 * ng, n), live.reshape(2 * ng, n)
    assert (lf <= flat).all()
    kk, pp, cc = k[keep], pm[keep], cm[keep]
    assert lf[cc, kk].all() and np.where(kk > 0, lf[pp, np.maximum(kk - 1, 0)], True).all()
    for s in range(n):
        for mode in np.flatnonzero(lf[:, s]):
            assert ((kk == s) & (cc == mode)).any()
            assert s == n - 1 or ((kk == s + 1) & (pp == mode)).any()
    # live = on some complete mode sequence through the surviving pairs (reachability both ways)
    pairs = set(zip(k.tolist(), pm.tolist(), cm.tolist()))
    fwd = [{c for (a, b, c) in pairs if a == 0 and b == x0_mode}]
    for s in range(1, n):
        fwd.append({c for (a, b, c) in pairs if a == s and b in fwd[-1]})
    bwd = [set(range(2 * ng))]
    for s in range(n - 1, 0, -1):
        bwd.insert(0, {b for (a, b, c) in pairs if a == s and c in bwd[0]})
    on_path = np.zeros_like(flat)
    for s in range(n):
        on_path[list(fwd[s] & bwd[s]), s] = True
    assert np.array_equal(lf, on_path)
