"""Costate-guided mode sequence (phev_ocp.methods.nlp_sequence): Viterbi vs brute force on
model-computed tables, the mode mask, and DP's costate on a whole cycle (< 2 min in all)."""
from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from phev_ocp.models.signature import MARGIN_NAMES
from phev_ocp.problem import load_problem
from phev_ocp.results import controls_matrix, result_from_controls
from phev_ocp.methods.nlp_sequence import (PENALTY_KG, TIE_KG, costate_mode_sequence,
                                           soc_targeting_lambda, transition_table, viterbi)

N_TAU = 5
K0, H = 16, 4  # manhattan accelerates from 5.6 to 8.4 m/s over steps 16-19: starts, shifts matter


def _problem(name, **sets):
    return load_problem(f"problems/{name}.yaml", {"solver": "dp_fast", **sets})


def _window(inputs, k0, h):
    """The v of steps k0 .. k0+h-1 as an inputs-like object (all the sequence code reads)."""
    return SimpleNamespace(v=np.ascontiguousarray(inputs.v[:, k0:k0 + h]))


def _reference_costs(model, v, soc_traj, lam, n_tau):
    """C[k, m', m] straight from ``model.evaluate`` (the full step, battery included): every
    (previous mode, mode, tau level) column of every step in one batched call."""
    G = model.n_gears
    S = 2 * G
    n = v.shape[1]
    ext = model.extended
    # full load per (step, gear) from the engine_torque_max margin at tau_eR = 0, engine on
    k1 = np.repeat(np.arange(n), G)
    g1 = np.tile(np.arange(1, G + 1), n)
    U1 = controls_matrix(model, np.zeros(k1.size), np.ones(k1.size), g1)
    X1 = model.encoder.x(soc_traj[k1], 1, g1)
    out1 = model.evaluate(X1, U1, v[:, k1])
    tmax = np.maximum(out1["margins"][MARGIN_NAMES.index("engine_torque_max_nm")], 0).reshape(n, G)
    lv = np.linspace(0, 1, n_tau)
    prevs = range(S) if ext else [0]
    cols = [(k, p, c, l) for k in range(n) for p in prevs for c in range(S)
            for l in (range(n_tau) if c >= G else [0])]
    k, p, c, l = (np.array(a) for a in zip(*cols))
    e, g = c // G, c % G + 1
    tau = np.where(e == 1, lv[l] * tmax[k, g - 1], 0.0)
    U = controls_matrix(model, tau, e, g)
    X = model.encoder.x(soc_traj[k], p // G, p % G + 1)
    out = model.evaluate(X, U, v[:, k])
    keep = [i for i, name in enumerate(MARGIN_NAMES) if not name.startswith("soc_")]
    feas = (out["margins"][keep] >= -1e-9).all(axis=0)
    cost = out["fuel_kg"].ravel() + lam * (soc_traj[k] - out["x_next"][0])
    cost = np.where(feas, cost, np.inf)
    C = np.full((n, S, S), np.inf)
    np.minimum.at(C, (k, p, c), cost)
    if not ext:
        C[:] = C[:, :1, :]
    return C


@pytest.mark.parametrize("name", ["manhattan_ext_bwd", "manhattan_bwd"])
@pytest.mark.parametrize("lam", [3.9, 9.0])
def test_viterbi_equals_brute_force_over_all_mode_sequences(name, lam):
    pr = _problem(name)
    m = pr.model
    inp = _window(pr.inputs, K0, H)
    soc = np.array([0.300, 0.301, 0.299, 0.3005])
    x0 = m.x_vector(soc[0], 1, 3)  # engine on in gear 3 before the window
    C_ref = _reference_costs(m, inp.v, soc, lam, N_TAU)
    tb = transition_table(m, inp, soc, H, x0=x0, n_tau=N_TAU, battery="exact")
    gear, en, info = costate_mode_sequence(m, inp, soc, lam, H, x0=x0, table=tb)
    # every sequence of H modes (24^4 = 331776), from x0's mode
    init = (1 * m.n_gears + 3 - 1) if m.extended else 0
    tot = C_ref[0, init][:, None, None, None] + C_ref[1][:, :, None, None] \
        + C_ref[2][None, :, :, None] + C_ref[3][None, None, :, :]
    best = float(tot.min())
    assert np.isfinite(best)
    # optimal up to the Viterbi's tie-break (TIE_KG per mode change)
    assert info["predicted_cost_kg"] == pytest.approx(best, rel=1e-12, abs=H * TIE_KG)
    modes = en * m.n_gears + gear - 1
    prev = np.concatenate([[init], modes[:-1]])
    assert float(C_ref[np.arange(H), prev, modes].sum()) == pytest.approx(info["predicted_cost_kg"],
                                                                         rel=1e-12, abs=1e-15)
    # the table holds the model's numbers: equal where feasible, penalised / absent elsewhere
    C_tab = tb.transition_costs(lam)[0]
    # transitions that can occur: from x0's mode at step 0, from a mode feasible at k-1 after
    reach = np.zeros(C_ref.shape, dtype=bool)
    reach[0, init] = True
    reach[1:] = np.isfinite(C_ref[:-1]).any(axis=1)[:, :, None]
    fin = np.isfinite(C_ref) & reach
    if not m.extended:
        assert (tb.prev == -1).all()  # BWD: one evaluation per mode, not per (prev, mode)
    assert np.allclose(C_tab[fin], C_ref[fin], rtol=1e-12, atol=1e-15)
    assert (C_tab[reach & ~fin] >= PENALTY_KG).all()
    assert info["n_steps_without_feasible_mode"] == 0


def test_viterbi_matches_enumeration_on_random_tables():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n, S = 4, 5
        C = rng.random((n, S, S))
        C[rng.random((n, S, S)) < 0.3] = np.inf
        init = int(rng.integers(S))
        best = min((sum(C[k, ([init] + list(s))[k], s[k]] for k in range(n)), s)
                   for s in itertools.product(range(S), repeat=n))
        modes, total = viterbi(C, init)
        assert total == pytest.approx(best[0]) or (np.isinf(total) and np.isinf(best[0]))
        if np.isfinite(total):
            assert sum(C[k, ([init] + modes.tolist())[k], modes[k]] for k in range(n)) == pytest.approx(total)


_MASK_PROBLEM = {}


def _mask_setup():
    if not _MASK_PROBLEM:
        pr = _problem("manhattan_ext_bwd", horizon_steps=40)
        _MASK_PROBLEM["pr"] = pr
    return _MASK_PROBLEM["pr"]


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), density=st.floats(0.05, 0.9), lam=st.floats(0.0, 12.0))
def test_sequence_never_leaves_the_allowed_mask(seed, density, lam):
    pr = _mask_setup()
    m, inp, n = pr.model, pr.inputs, pr.inputs.n_steps
    rng = np.random.default_rng(seed)
    allowed = rng.random((2, m.n_gears, n)) < density
    empty_steps = rng.random(n) < 0.1
    allowed[:, :, empty_steps] = False
    gear, en, info = costate_mode_sequence(m, inp, np.full(n, 0.3), lam, n, allowed=allowed,
                                           x0=pr.x0(), n_tau=3)
    nonempty = allowed.any(axis=(0, 1))
    assert allowed[en[nonempty], gear[nonempty] - 1, np.flatnonzero(nonempty)].all()
    assert info["steps_with_empty_mask"] == np.flatnonzero(~nonempty).tolist()
    assert ((gear >= 1) & (gear <= m.n_gears)).all() and set(np.unique(en)) <= {0, 1}


def test_bad_arguments_raise():
    pr = _problem("manhattan_bwd", horizon_steps=5)
    m, inp = pr.model, pr.inputs
    with pytest.raises(ValueError, match=">= 0"):
        costate_mode_sequence(m, inp, np.full(5, 0.3), -1.0, 5)
    with pytest.raises(ValueError, match="shape"):
        costate_mode_sequence(m, inp, np.full(5, 0.3), np.ones(4), 5)
    with pytest.raises(ValueError, match="allowed"):
        costate_mode_sequence(m, inp, np.full(5, 0.3), 1.0, 5, allowed=np.ones((2, 3, 5), bool))


def test_dp_costate_gives_a_sequence_close_to_dp_on_manhattan_ext_bwd():
    """lam = -dV/dSoC of DP (dp_fast) along DP's path; the SoC-targeted sequence, re-simulated,
    must be feasible and within 3 % of DP's fuel once the SoC difference is priced at lam."""
    from phev_ocp.methods.dp import DPSolver

    pr = _problem("manhattan_ext_bwd")
    m, inp, n = pr.model, pr.inputs, pr.inputs.n_steps
    dp, vf = DPSolver.from_options(pr.solver.options).solve_with_value(pr)
    assert dp.status == "ok"
    tr = dp.trajectory
    soc = tr["soc"]
    soc_next = np.append(soc[1:], dp.summary["soc_final"])
    en_dp, g_dp = tr["engine_on"].astype(int), tr["gear"].astype(int)
    lam = np.array([-vf.dV_dsoc(k + 1, soc_next[k], en_dp[k], g_dp[k]) for k in range(n)])
    lam = np.maximum(np.where(np.isfinite(lam), lam, np.nanmedian(lam)), 0.0)
    tb = transition_table(m, inp, soc, n, x0=pr.x0())
    gear, en, tau, info = soc_targeting_lambda(m, inp, soc, lam, n, pr.soc_final, x0=pr.x0(),
                                               table=tb, side="closest")
    assert info["bracketed"]
    res = result_from_controls(m, inp, pr.x0(), controls_matrix(m, tau, en, gear), method="seq",
                               cycle="manhattan", soc_target=pr.soc_final)
    assert res.status == "ok", res.message
    s, sd = res.summary, dp.summary
    assert abs(s["soc_final"] - sd["soc_final"]) < 0.02
    rho = m.params.engine.fuel_density_kg_per_l
    lam_bar = float(np.median(lam))
    corrected_l = s["fuel_l"] + lam_bar * (s["soc_final"] - sd["soc_final"]) * -1 / rho
    print(f"DP {sd['fuel_l']:.4f} L at {sd['soc_final']:.4f}; sequence {s['fuel_l']:.4f} L at "
          f"{s['soc_final']:.4f} (SoC-corrected {corrected_l:.4f} L), table {info['table_s']:.2f} s, "
          f"targeting {info['wall_s']:.2f} s")
    assert abs(corrected_l / sd["fuel_l"] - 1) < 0.03
    # the transitions are priced: far fewer engine starts than steps with the engine on
    assert s["n_engine_on"] < 0.5 * en.sum()


def test_step_without_feasible_mode_falls_back_to_the_least_violating_one():
    pr = _mask_setup()
    m, inp, n = pr.model, pr.inputs, pr.inputs.n_steps
    assert inp.speed_mps[3] == 0.0  # standstill: the engine cannot run (idle-speed bound)
    allowed = np.ones((2, m.n_gears, n), dtype=bool)
    allowed[0, :, 3] = False  # only engine-on modes at step 3
    gear, en, info = costate_mode_sequence(m, inp, np.full(n, 0.3), 3.9, n, allowed=allowed,
                                           x0=pr.x0(), n_tau=3)
    assert info["steps_without_feasible_mode"] == [3]
    assert info["steps_violating"] == [3]
    assert en[3] == 1
    res = result_from_controls(m, inp, pr.x0(), controls_matrix(m, info["tau_eR_nm"], en, gear),
                               method="seq", cycle="manhattan")
    assert res.status == "infeasible" and "engine_speed_min" in res.message
