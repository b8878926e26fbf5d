"""Per-step mode masks and an ECMS-like warm start, from batched evaluations of the model.

A *mode* is (gear j, engine status e).  All candidate points of every step are evaluated in
one batched call of the model's ``step``; nothing here re-writes an equation of the model.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..models.signature import MARGIN_NAMES
from ..results import controls_matrix, rollout

# Margins that depend on SoC (they are enforced by the NLP, not used to rule a mode out).
_SOC_MARGINS = ("soc_min", "soc_max")


@dataclass
class ModeTable:
    """Candidate points of every step and which modes are usable.

    Attributes
    ----------
    valid : ndarray of bool, shape (2, n_gears, N)
        ``valid[e, j, k]``: mode (gear j+1, engine e) has a feasible point at step k (evaluated
        without shift/start transients and at the initial SoC).
    tau, en, gear : ndarray, shape (M, N)
        Candidate controls (M candidates per step, gear 1-based).
    fuel_kg, e_batt_j : ndarray, shape (M, N)
        Fuel and battery energy of each candidate.
    feasible : ndarray of bool, shape (M, N)
    engine_max_torque_nm : ndarray, shape (n_gears, N)
        The model's ``engine_torque_max_nm`` margin with the engine on at tau_eR = 0 in every
        gear, i.e. the full-load torque at that gear's speed.
    """

    valid: np.ndarray
    tau: np.ndarray
    en: np.ndarray
    gear: np.ndarray
    fuel_kg: np.ndarray
    e_batt_j: np.ndarray
    feasible: np.ndarray
    engine_max_torque_nm: np.ndarray

    @property
    def gear_mask(self) -> np.ndarray:
        """(n_gears, N): gears usable in at least one engine status."""
        return self.valid.any(axis=0)

    @property
    def engine_mask(self) -> np.ndarray:
        """(N,): the engine can run in at least one gear."""
        return self.valid[1].any(axis=0)


def mode_table(model, inputs, soc0: float, n: int, n_tau: int = 9, tol: float = 1e-9) -> ModeTable:
    """Evaluate every (gear, engine, tau_eR level) candidate of the first ``n`` steps in batch.

    The engine torque levels are fractions of the full-load torque at the mode's speed (read
    from the model's own ``engine_torque_max_nm`` margin at tau_eR = 0).
    """
    ng = model.n_gears
    v = inputs.v[:, :n]
    kk = np.arange(n)
    # pass 1: every mode at tau_eR = 0 (gives EV points and the full-load torque)
    gears = np.repeat(np.arange(1, ng + 1), 1)
    cols_k, cols_g, cols_e = [], [], []
    for e in (0, 1):
        for j in gears:
            cols_k.append(kk)
            cols_g.append(np.full(n, j))
            cols_e.append(np.full(n, e))
    ck, cg, ce = (np.concatenate(a) for a in (cols_k, cols_g, cols_e))
    out0 = _eval(model, soc0, np.zeros(ck.size), ce, cg, v[:, ck])
    tmax_margin = out0["margins"][MARGIN_NAMES.index("engine_torque_max_nm")]
    tmax = np.maximum(tmax_margin, 0.0)
    on = ce == 1
    engine_max = np.zeros((ng, n))
    engine_max[cg[on] - 1, ck[on]] = tmax_margin[on]
    # pass 2: engine-on candidates at fractions of full load
    fr = np.linspace(0.0, 1.0, n_tau)[1:]
    k2 = np.tile(ck[on], fr.size)
    g2 = np.tile(cg[on], fr.size)
    t2 = np.concatenate([f * tmax[on] for f in fr])
    out2 = _eval(model, soc0, t2, np.ones(k2.size), g2, v[:, k2])
    K = np.concatenate([ck, k2])
    G = np.concatenate([cg, g2])
    E = np.concatenate([ce, np.ones(k2.size)])
    T = np.concatenate([np.zeros(ck.size), t2])
    marg = np.hstack([out0["margins"], out2["margins"]])
    keep = [i for i, m in enumerate(MARGIN_NAMES) if m not in _SOC_MARGINS]
    feas = (marg[keep] >= -tol).all(axis=0)
    fuel = np.concatenate([out0["fuel_kg"].ravel(), out2["fuel_kg"].ravel()])
    pb = np.concatenate([out0["p_batt_w"].ravel(), out2["p_batt_w"].ravel()])
    td = model.dt_s
    # arrange candidates as (M, N): candidates of step k are the columns with K == k, in order
    order = np.lexsort((np.arange(K.size), K))
    m = K.size // n
    def arr(a):
        return a[order].reshape(n, m).T
    valid = np.zeros((2, ng, n), dtype=bool)
    np.logical_or.at(valid, (E.astype(int), G - 1, K), feas)
    return ModeTable(valid=valid, tau=arr(T), en=arr(E), gear=arr(G).astype(int),
                     fuel_kg=arr(fuel), e_batt_j=arr(pb * td), feasible=arr(feas),
                     engine_max_torque_nm=engine_max)


def _eval(model, soc0, tau, en, gear, v):
    u = controls_matrix(model, tau, en, gear)
    if model.extended:
        # no transient: previous engine status and gear equal the current ones
        x = np.zeros((model.nx, tau.size))
        x[0] = soc0
        x[1] = en
        x[2:] = u[2:]
    else:
        x = np.full((1, tau.size), soc0)
    return model.evaluate(x, u, v)


def ecms_warm_start(model, inputs, x0, soc_f: float, table: ModeTable, n: int,
                    iters: int = 40) -> tuple[np.ndarray, dict]:
    """Per-step argmin of ``fuel + lambda * E_batt`` over the candidates, lambda bisected so that
    the re-simulated final SoC meets ``soc_f``.  Returns (U, info).

    This is an integer, model-consistent control sequence (a warm start, not an optimum).
    """
    fuel = np.where(table.feasible, table.fuel_kg, np.inf)
    none_ok = ~table.feasible.any(axis=0)
    def controls(lam):
        c = fuel + lam * table.e_batt_j
        if none_ok.any():
            c[:, none_ok] = table.fuel_kg[:, none_ok] + lam * table.e_batt_j[:, none_ok]
        i = np.argmin(c, axis=0)
        cols = np.arange(n)
        return controls_matrix(model, table.tau[i, cols], table.en[i, cols], table.gear[i, cols])
    def soc_end(U):
        return float(rollout(model, inputs, x0, U)["x_final"][0])
    lo, hi = 0.0, 2e-7  # kg/J; 1 J from fuel at 40 % costs 5.8e-8 kg
    U_lo, U_hi = controls(lo), controls(hi)
    s_lo, s_hi = soc_end(U_lo), soc_end(U_hi)
    for _ in range(20):
        if s_hi >= soc_f:
            break
        hi *= 2
        U_hi = controls(hi)
        s_hi = soc_end(U_hi)
    best = (U_lo, s_lo, lo) if abs(s_lo - soc_f) < abs(s_hi - soc_f) else (U_hi, s_hi, hi)
    if s_lo < soc_f <= s_hi:
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            U = controls(mid)
            s = soc_end(U)
            if abs(s - soc_f) < abs(best[1] - soc_f):
                best = (U, s, mid)
            if s < soc_f:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-12:
                break
    U, s, lam = best
    return U, {"lambda_kg_per_j": lam, "soc_final": s, "steps_without_feasible_mode": int(none_ok.sum())}
