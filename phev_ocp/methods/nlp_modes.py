"""Per-step mode masks and an ECMS-like warm start, from batched evaluations of the model.

A *mode* is (engine status, gear).  The candidates of every step are those of the one
enumerator, :mod:`phev_ocp.models.modes` (engine off in every usable gear, engine on at fractions
of the full-load torque), and all of them are evaluated in one batched call of the model's
``step``; nothing here re-writes an equation or a bound of the model.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..models.modes import MARGIN_TOL, ModeScreen, candidates, screen_modes
from ..models.signature import MARGIN_NAMES
from ..results import controls_matrix, rollout

# Margins that depend on SoC (they are enforced by the NLP, not used to rule a mode out).
_SOC_MARGINS = ("soc_min", "soc_max")


@dataclass
class ModeTable:
    """Candidate points of every step and which modes are usable.

    Attributes
    ----------
    screen : ModeScreen
        The model's mode screen of the window at the initial SoC.
    valid : ndarray of bool, shape (2, n_gears, N)
        ``valid[e, j, k]``: mode (engine e, gear j+1) has a feasible candidate at step k
        (evaluated without shift/start transients and at the initial SoC).
    tau, en, gear : ndarray, shape (M, N)
        Candidate controls (up to M candidates per step, gear 1-based; a step with fewer is
        padded with infeasible entries of infinite fuel).
    fuel_kg, e_batt_j : ndarray, shape (M, N)
        Fuel and battery energy of each candidate.
    feasible : ndarray of bool, shape (M, N)
    fuel_per_engine_work_kg_per_j : float
        The lowest fuel per unit of delivered engine work among the feasible engine-on
        candidates: the scale of the price of battery energy (inf if the engine never runs).
    """

    screen: ModeScreen
    valid: np.ndarray
    tau: np.ndarray
    en: np.ndarray
    gear: np.ndarray
    fuel_kg: np.ndarray
    e_batt_j: np.ndarray
    feasible: np.ndarray
    fuel_per_engine_work_kg_per_j: float

    @property
    def engine_max_torque_nm(self) -> np.ndarray:
        """(n_gears, N): the model's full-load torque in every gear (the screen's)."""
        return self.screen.engine_max_torque_nm

    @property
    def gear_mask(self) -> np.ndarray:
        """(n_gears, N): gears usable in at least one engine status."""
        return self.valid.any(axis=0)

    @property
    def engine_mask(self) -> np.ndarray:
        """(N,): the engine can run in at least one gear."""
        return self.valid[1].any(axis=0)


def mode_table(model, v, soc0: float, n_tau: int = 9) -> ModeTable:
    """Evaluate the candidates of every step of the window ``v`` (3 x N) in one batched call.

    The candidates are :func:`phev_ocp.models.modes.candidates` with ``n_tau`` torque levels; a
    mode is valid at a step if one of its candidates meets every margin but the SoC window.
    """
    v = np.asarray(v, float)
    n = v.shape[1]
    screen = screen_modes(model, v, soc=soc0)
    per_step = [candidates(screen, k, n_tau) for k in range(n)]
    K = np.concatenate([np.full(c.size, k) for k, c in enumerate(per_step)])
    E = np.concatenate([c.engine_on for c in per_step])
    G = np.concatenate([c.gear for c in per_step])
    T = np.concatenate([c.tau_eR_nm for c in per_step])
    enc = model.encoder
    # no transient: the previous engine status and gear are the current ones
    out = model.evaluate(enc.x(np.full(K.size, soc0), E, G), enc.u(T, E, G), v[:, K])
    keep = [i for i, m in enumerate(MARGIN_NAMES) if m not in _SOC_MARGINS]
    feas = (out["margins"][keep] >= -MARGIN_TOL).all(axis=0)
    valid = np.zeros((2, model.n_gears, n), dtype=bool)
    np.logical_or.at(valid, (E.astype(int), G - 1, K), feas)
    work = out["tau_e_nm"].ravel() * out["omega_e_radps"].ravel() * model.dt_s
    fuel = out["fuel_kg"].ravel()
    useful = feas & (E == 1) & (work > 0)
    price = float(np.min(fuel[useful] / work[useful])) if useful.any() else np.inf
    # candidates of step k are the columns with K == k, in order; padded to M per step
    counts = np.bincount(K, minlength=n)
    m = int(counts.max(initial=0))
    row = np.arange(K.size) - np.repeat(np.cumsum(counts) - counts, counts)

    def arr(a, pad, dtype=float):
        o = np.full((m, n), pad, dtype=dtype)
        o[row, K] = a
        return o

    return ModeTable(screen=screen, valid=valid, tau=arr(T, 0.0), en=arr(E, 0.0), gear=arr(G, 1, int),
                     fuel_kg=arr(fuel, np.inf), e_batt_j=arr(out["p_batt_w"].ravel() * model.dt_s, 0.0),
                     feasible=arr(feas, False, bool), fuel_per_engine_work_kg_per_j=price)


def ecms_warm_start(model, inputs, x0, soc_f: float, table: ModeTable, n: int,
                    iters: int = 40) -> tuple[np.ndarray, dict]:
    """Per-step argmin of ``fuel + lambda * E_batt`` over the candidates, lambda bisected so that
    the re-simulated final SoC meets ``soc_f``.  Returns (U, info).

    This is an integer, model-consistent control sequence (a warm start, not an optimum).  The
    bisection starts from the model's own price scale: the best fuel per unit of engine work
    among the candidates (``ModeTable.fuel_per_engine_work_kg_per_j``), doubled until it charges
    enough.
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

    lo = 0.0
    hi = table.fuel_per_engine_work_kg_per_j if np.isfinite(table.fuel_per_engine_work_kg_per_j) else 0.0
    U_lo, U_hi = controls(lo), controls(hi)
    s_lo, s_hi = soc_end(U_lo), soc_end(U_hi)
    for _ in range(20 if hi > 0 else 0):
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
