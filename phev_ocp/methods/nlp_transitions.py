"""Lifted mode transitions: EXT-BWD's relaxation with its transient terms (docs/nlp.md).

EXT-BWD's transient terms are products of the current and the previous step's indicators
(``en (1 - en_prev)``, ``g.g_prev``, the stage overlaps ...).  Evaluated at fractional
indicators they are indefinite polynomials with kinks, and IPOPT does not converge on them.

They act on the rest of the model only through two numbers per step (``powertrain.step_outputs``,
argument ``transients``): the engine torque reduction ``r_c`` and the M/G torque of the
transient power ``tau_transient``.  At a one-hot transition (previous mode i, mode j) of step k
both are constants of the cycle, since the speeds are fixed by the gear and the wheel speed.
So the relaxation gets one weight ``z >= 0`` per (step, previous mode, mode) and

* ``r_c[k] = sum z r_c(i -> j, k)``, ``tau_transient[k] = sum z tau_transient(i -> j, k)``, the
  constants from one batched call of the model's ``step`` at the one-hot pairs;
* marginals: the weights of the pairs *into* engine status / gear of step k sum to ``en[k]`` /
  ``g[k]``, those *out of* the engine status / gear of step k - 1 to ``en[k-1]`` / ``g[k-1]``.

Every row is linear, so the bilinear products become linear in ``z`` (the transportation
polytope of the two steps' mode weights).  At one-hot ``en``, ``g`` the marginals force ``z``
onto the one pair of the sequence, so the NLP is the model there, transients included.  The
weights of step k's pairs and its two transient numbers are NLP variables; the nonlinear stage
is BWD's plus those two inputs, and the stage derivatives stay compiled (:mod:`phev_ocp.ocp.derivatives`).

Pairs are those between modes of the mode mask (:class:`.nlp_modes.ModeTable`).  At a
standstill step (wheel at rest at both ends of the step, no wheel torque) every gear costs the
same and no transient arises, so only gear-keeping pairs are kept there, except at the last
step of a standstill, where every gear may be entered.  Modes that no pair enters or leaves
leave the mask (:func:`live_modes`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sps

from ..models.modes import MARGIN_TOL, torque_fractions
from ..models.signature import MARGIN_NAMES
from ..ocp.horizon import HorizonOCP


@dataclass
class TransitionLift:
    """Lifted transitions of one problem: the pairs, their transient constants and the rows.

    Attributes
    ----------
    step, prev_mode, mode : ndarray of int, shape (P,)
        Step of each pair and its previous / current mode ``e * n_gears + (gear - 1)``.
    r_c, tau_transient_nm : ndarray, shape (P,)
        The model's ``r_c`` and ``tau_transient_nm`` at the pair (one-hot indicators).
    rows : scipy.sparse.csr_matrix
        Linear equality rows ``rows @ [w; z] = 0`` (marginals and the two definitions).
    n_gears : int
    live : ndarray of bool, shape (2, n_gears, N)
        The modes the pairs join (:func:`live_modes`): the mode mask of the lifted NLP.
    """

    step: np.ndarray
    prev_mode: np.ndarray
    mode: np.ndarray
    r_c: np.ndarray
    tau_transient_nm: np.ndarray
    rows: sps.csr_matrix
    n_gears: int
    live: np.ndarray

    @property
    def n_pairs(self) -> int:
        return int(self.step.size)

    def transient_bounds(self, n: int) -> tuple[dict, dict]:
        """Per-step bounds of ``r_c`` and ``tau_transient_nm``: the range of the step's pair
        constants, which any convex combination of them obeys (``pack_w`` keywords)."""
        lo, hi = {}, {}
        for name in ("r_c", "tau_transient_nm"):
            vals = getattr(self, name)
            a, b = np.full(n, np.inf), np.full(n, -np.inf)
            np.minimum.at(a, self.step, vals)
            np.maximum.at(b, self.step, vals)
            empty = a > b  # a step without pairs: the NLP is infeasible there whatever the bound
            lo[name], hi[name] = np.where(empty, 0.0, a), np.where(empty, 0.0, b)
        return lo, hi

    def weights_of_sequence(self, engine_on, gear, x0_mode: int) -> np.ndarray:
        """``z`` of an integer mode sequence (1 on the pair it uses, where the pair exists)."""
        modes = np.asarray(engine_on, dtype=int) * self.n_gears + np.asarray(gear, dtype=int) - 1
        prev = np.concatenate([[x0_mode], modes[:-1]])
        z = np.zeros(self.n_pairs)
        hit = (self.prev_mode == prev[self.step]) & (self.mode == modes[self.step])
        z[hit] = 1.0
        return z


def _standstill(v) -> np.ndarray:
    """Steps with the wheel at rest at both ends and no wheel torque: every entry of ``v`` is 0."""
    return np.all(np.abs(np.asarray(v, float)) < 1e-9, axis=0)


def transition_pairs(valid: np.ndarray, standstill: np.ndarray, x0_mode: int):
    """Pairs (step, previous mode, mode) between masked modes (module doc).

    Parameters
    ----------
    valid : ndarray of bool, shape (2, n_gears, N)
        Mode mask ``valid[e, j, k]``.
    standstill : ndarray of bool, shape (N,)
    x0_mode : int
        Mode of the initial state (the previous mode of step 0).
    """
    _, ng, n = valid.shape
    flat = valid.reshape(2 * ng, n)  # mode e * ng + j
    steps, prevs, curs = [], [], []
    for k in range(n):
        cur = np.flatnonzero(flat[:, k])
        prev = np.array([x0_mode]) if k == 0 else np.flatnonzero(flat[:, k - 1])
        P, C = np.meshgrid(prev, cur, indexing="ij")
        P, C = P.ravel(), C.ravel()
        if standstill[k] and k + 1 < n and standstill[k + 1]:
            keep = (P % ng) == (C % ng)
            P, C = P[keep], C[keep]
        steps.append(np.full(P.size, k))
        prevs.append(P)
        curs.append(C)
    return np.concatenate(steps), np.concatenate(prevs), np.concatenate(curs)


def lift_x0_mode(model, x0) -> int:
    """Mode ``e * n_gears + (gear - 1)`` of an EXT-BWD initial state."""
    return int(model.encoder.x_mode(np.asarray(x0, float).ravel()))


def _one_hot_points(model, x0, pm, cm, tau):
    enc = model.encoder
    soc = enc.split_x(np.asarray(x0, float).ravel())["soc"]
    (e_prev, g_prev), (e, g) = enc.mode_parts(pm), enc.mode_parts(cm)
    return enc.x(np.full(np.size(pm), soc), e_prev, g_prev), enc.u(tau, e, g)


def _at_zero_torque(model, v, x0, k, pm, cm, p_model) -> dict:
    """The model's outputs at the one-hot pairs with tau_eR = 0, in one batched call."""
    x, u = _one_hot_points(model, x0, pm, cm, np.zeros(k.size))
    return model.evaluate(x, u, v[:, k], p_model)


def feasible_pairs(model, v, x0, k, pm, cm, p_model, engine_max_torque_nm, n_tau: int = 9,
                   at_zero_torque: dict | None = None) -> np.ndarray:
    """Which pairs have a feasible point: the model's ``step`` at the one-hot pair, with its
    transients, meets every margin but the SoC window at some engine torque (tau_eR = 0 and
    ``n_tau - 1`` fractions of the gear's full-load torque when the engine is on), evaluated at
    the initial SoC in batched calls.  This is the mode mask's test (:func:`.nlp_modes.mode_table`)
    applied to transitions: a start at crawling speed whose slip loss the M/G cannot carry is
    ruled out here, where the mode mask (without transients) allows both of its modes.
    ``at_zero_torque`` reuses the tau_eR = 0 outputs of the same pairs if the caller has them."""
    ng = model.n_gears
    on = cm >= ng
    if at_zero_torque is None:
        at_zero_torque = _at_zero_torque(model, v, x0, k, pm, cm, p_model)
    tmax = np.maximum(engine_max_torque_nm[cm % ng, k], 0.0)
    fr = torque_fractions(n_tau, include_zero=False)
    idx = np.concatenate([np.flatnonzero(on)] * fr.size)
    tau = np.concatenate([f * tmax[on] for f in fr])
    x, u = _one_hot_points(model, x0, pm[idx], cm[idx], tau)
    margins = np.hstack([at_zero_torque["margins"], model.evaluate(x, u, v[:, k[idx]], p_model)["margins"]])
    idx = np.concatenate([np.arange(k.size), idx])
    keep = [i for i, name in enumerate(MARGIN_NAMES) if name not in ("soc_min", "soc_max")]
    ok_col = (margins[keep] >= -MARGIN_TOL).all(axis=0)
    ok = np.zeros(k.size, dtype=bool)
    np.logical_or.at(ok, idx, ok_col)
    # a step none of whose pairs passes keeps them all (the NLP then reports the infeasibility)
    none = ~np.bincount(k, weights=ok, minlength=int(k.max()) + 1).astype(bool)
    return ok | none[k]


def live_modes(valid: np.ndarray, k, pm, cm) -> tuple[np.ndarray, np.ndarray]:
    """The masked modes that a mode sequence through the pairs can use, and the pairs between them.

    A mode of step s with no pair into it (from a usable mode of step s - 1) or, before the last
    step, none out of it has weight 0 in every feasible point, so its marginal row would pin the
    gear weight at its bound 0 with no pair weight in it: a degenerate vertex on which IPOPT
    stalls (docs/nlp.md, "Second pass" and "Third pass").  Such modes leave the mask, and their
    pairs the lift, until every remaining mode has a pair in and out.

    Returns
    -------
    live : ndarray of bool, shape (2, n_gears, N)
        The mask ``valid`` without those modes.
    keep : ndarray of bool, shape (P,)
        The pairs between live modes.
    """
    _, ng, n = valid.shape
    flat = valid.reshape(2 * ng, n).copy()
    later = k >= 1
    while True:
        keep = flat[cm, k] & np.where(later, flat[pm, np.maximum(k - 1, 0)], True)
        has_in = np.zeros_like(flat)
        has_in[cm[keep], k[keep]] = True
        has_out = np.zeros_like(flat)
        has_out[:, n - 1] = True
        has_out[pm[keep & later], k[keep & later] - 1] = True
        live = flat & has_in & has_out
        if (live == flat).all():
            return live.reshape(2, ng, n), keep
        flat = live


def engine_must_run(live: np.ndarray) -> np.ndarray:
    """Steps at which every usable mode has the engine on: there ``en = 1`` is a bound of the lifted
    NLP, and no row (:func:`transition_lift`)."""
    return live[1].any(axis=0) & ~live[0].any(axis=0)


def speed_rows_needed(live: np.ndarray) -> np.ndarray:
    """Steps at which the relaxation's engine-speed rows ``en * (omega_e - limit) >= 0`` can bind.

    A mix of gears that are all usable with the engine on keeps the engine speed inside its
    range, so the rows only matter at a step with a usable gear the engine cannot run in (a
    gear usable with the engine off only), and only if the engine may be on there.  Elsewhere
    they are redundant, or ``0 >= 0`` where the engine must be off: both degenerate rows on
    which IPOPT stalls (docs/nlp.md)."""
    on = live[1]
    return on.any(axis=0) & (live.any(axis=0) & ~on).any(axis=0)


def transition_lift(model, v, valid: np.ndarray, x0: np.ndarray, lay, p_model,
                    engine_max_torque_nm: np.ndarray | None = None) -> TransitionLift:
    """The lifted transitions of the window ``v`` (3 x H) from ``x0`` (module doc) for the
    horizon OCP's layout ``lay`` (:class:`~phev_ocp.ocp.horizon.HorizonLayout`).

    The transient constants come from one batched evaluation of ``model.step`` at the one-hot
    pairs with the model parameters ``p_model`` (its transient scales included).  With
    ``engine_max_torque_nm`` (``ModeTable.engine_max_torque_nm``) pairs without a feasible point
    are left out (:func:`feasible_pairs`).
    """
    n, ng = lay.H, lay.n_gears
    v = np.asarray(v, float)
    k, pm, cm = transition_pairs(valid, _standstill(v), lift_x0_mode(model, x0))
    # the transient terms do not depend on SoC or torque: the tau_eR = 0 outputs give them
    out = _at_zero_torque(model, v, x0, k, pm, cm, p_model)
    r_c = np.asarray(out["r_c"]).ravel()
    tau_tr = np.asarray(out["tau_transient_nm"]).ravel()
    if engine_max_torque_nm is not None:
        keep = feasible_pairs(model, v, x0, k, pm, cm, p_model, engine_max_torque_nm, at_zero_torque=out)
        k, pm, cm, r_c, tau_tr = k[keep], pm[keep], cm[keep], r_c[keep], tau_tr[keep]
    live, keep = live_modes(valid, k, pm, cm)
    k, pm, cm, r_c, tau_tr = k[keep], pm[keep], cm[keep], r_c[keep], tau_tr[keep]
    P = k.size

    nw = lay.w.size
    iz = nw + np.arange(P)
    en_col, g_col, rc_col, tt_col = (lay.w.index(name) for name in ("engine_on", "gear_w", "r_c", "tau_transient_nm"))
    gear_ok = live.any(axis=0)
    # The engine rows are needed only where some gear may run with the engine on or off.  Where
    # every usable gear has one engine status, the engine status is a sum of gear weights: the
    # engine's in-row at s and out-row at s + 1 would be sums of gear rows, a linearly dependent
    # pair (IPOPT's multipliers then drift to 1e9, docs/nlp.md).  One row en = sum of the
    # engine-on gears' weights replaces them; at a step where the engine must be on, en is fixed
    # by its bounds (:func:`engine_must_run`).
    engine_free = (live[0] & live[1]).any(axis=0)
    engine_by_gear = live[1].any(axis=0) & ~engine_free & live[0].any(axis=0)
    r_i, c_i, vals = [], [], []
    row = 0

    def add_sum_row(cols_in, coefs, var_col):
        """The row ``sum coefs * w[cols_in] - w[var_col] = 0``."""
        nonlocal row
        r_i.extend([row] * (len(cols_in) + 1))
        c_i.extend(list(cols_in) + [var_col])
        vals.extend(list(coefs) + [-1.0])
        row += 1

    def add_row(zsel, var_col, coef=None):
        add_sum_row(iz[zsel].tolist(), (np.ones(zsel.size) if coef is None else coef[zsel]).tolist(), var_col)

    order = np.argsort(k, kind="stable")
    bounds = np.searchsorted(k[order], np.arange(n + 1))
    for s in range(n):
        sel = order[bounds[s]:bounds[s + 1]]
        if engine_free[s]:
            add_row(sel[cm[sel] >= ng], en_col[s])
        elif engine_by_gear[s]:
            on_gears = np.flatnonzero(live[1, :, s])
            add_sum_row(g_col[on_gears, s].tolist(), [1.0] * on_gears.size, en_col[s])
        for j in np.flatnonzero(gear_ok[:, s]):
            add_row(sel[cm[sel] % ng == j], g_col[j, s])
        if s >= 1:
            if engine_free[s - 1]:
                add_row(sel[pm[sel] >= ng], en_col[s - 1])
            # the last previous-gear row follows from the others and the two sums of weights
            for j in np.flatnonzero(gear_ok[:, s - 1])[:-1]:
                add_row(sel[pm[sel] % ng == j], g_col[j, s - 1])
        # where every pair of the step has the same constant, the variable's bounds
        # (:meth:`TransitionLift.transient_bounds`) fix it and the row would be empty
        for const, col in ((r_c / lay.scale("r_c"), rc_col[s]), (tau_tr / lay.scale("tau_transient_nm"), tt_col[s])):
            if sel.size and np.ptp(const[sel]) > 0.0:
                add_row(sel[const[sel] != 0.0], col, const)
    rows = sps.csr_matrix((vals, (r_i, c_i)), shape=(row, nw + P))
    return TransitionLift(step=k, prev_mode=pm, mode=cm, r_c=r_c, tau_transient_nm=tau_tr, rows=rows,
                          n_gears=ng, live=live)


#: Shift inside the pair entropy's logarithm: keeps it finite at IPOPT's relaxed bound z >= -1e-8.
ENTROPY_SHIFT = 1e-6


@functools.lru_cache(maxsize=None)
def _phi() -> ca.Function:
    """``z -> (phi(z), phi'(z), phi''(z))`` for one pair weight (:func:`pair_entropy_function`)."""
    z = ca.SX.sym("z")
    d = ENTROPY_SHIFT
    slope = (1 + d) * np.log1p(d) - d * np.log(d)
    phi = (z + d) * ca.log(z + d) - d * np.log(d) - slope * z
    dphi = ca.gradient(phi, z)
    return ca.Function("pair_phi", [z], [phi, dphi, ca.gradient(dphi, z)])


def pair_entropy_function(n_pairs: int, weight_g: float) -> ca.Function:
    """``z -> (value, gradient, Hessian)`` of the pair weights' entropy term (docs/nlp.md).

    The term is ``weight_g * sum(phi(z))`` with ``phi(z) = (z + d) ln(z + d) - d ln d - z ((1 + d)
    ln(1 + d) - d ln d)``, ``d = ENTROPY_SHIFT``: convex, and ``phi(0) = phi(1) = 0``, so it is 0 at
    every one-hot point (the NLP is the model there) and <= 0 between them (the relaxation stays a
    lower bound).  Its curvature ``weight_g / (z + d)`` removes the flat directions of the pair
    weights (transports with the same marginals and the same transient numbers).
    """
    z = ca.SX.sym("z", n_pairs)
    phi, dphi, d2phi = _phi().map(n_pairs)(z.T)
    return ca.Function("pair_entropy", [z], [weight_g * ca.sum2(phi), weight_g * dphi.T, ca.diag(weight_g * d2phi.T)],
                       ["z"], ["value", "grad", "hess"])


def pair_entropy_g(z: np.ndarray, weight_g: float) -> float:
    """The entropy term's value at the pair weights ``z`` (numeric, without building the NLP's
    Function)."""
    z = np.asarray(z, dtype=float).ravel()
    return float(weight_g * np.sum(np.asarray(_phi().map(z.size)(z[None, :])[0])))


def pair_entropy_floor_g(lift: "TransitionLift", weight_g: float) -> float:
    """The lowest value the entropy term can take: each step's pair weights sum to 1, and a sum of
    the convex ``phi`` over them is lowest where they are equal."""
    if weight_g == 0.0 or lift.n_pairs == 0:
        return 0.0
    counts = np.bincount(lift.step)
    counts = counts[counts > 0]
    return float(weight_g * sum(c * float(_phi()(1.0 / c)[0]) for c in counts))


def with_lifted_transitions(ocp: HorizonOCP, lift: TransitionLift, entropy_weight_g: float = 0.0) -> HorizonOCP:
    """``ocp`` (a relaxed horizon OCP with ``lifted_transients``) plus the pair weights as
    variables appended to ``w`` and ``lift.rows`` appended to ``g`` (= 0)
    (:meth:`~phev_ocp.ocp.horizon.HorizonOCP.appending`).  With ``entropy_weight_g`` > 0 the
    objective gets the pair entropy term of :func:`pair_entropy_function`."""
    if not ocp.options.lifted_transients:
        raise ValueError("the OCP was not built with lifted_transients")
    entropy = pair_entropy_function(lift.n_pairs, entropy_weight_g) if entropy_weight_g > 0.0 else None
    return ocp.appending(lift.rows, lift.n_pairs, entropy)
