"""The ECMS candidate grid as one CasADi Function (one call per control step).

Columns (fixed at build time, nothing is rebuilt per step):

* ``0 .. n-1``: engine off, ``tau_eR = 0``, gear ``g = 1..n`` (eq. 9 candidates);
* ``n + (g-1) L + j``: engine on, gear ``g``, torque level ``j = 0..L-1`` (eq. 8 candidates),
  ``L = 2 m + 1``.

The engine-on torque levels depend on the model's own outputs of the same step: the RB
engine torque ``tau* = P_e*/omega_e`` with ``P_e* = P_d(g) + P_batt*`` and
``P_d(g) = tau_is(g) omega_MG(g)`` (eq. 3 through the model's ``tau_is_nm`` output).  The
levels are ``tau* + w (tau_hi - tau*) j/m`` above and ``tau* - w (tau* - tau_lo) j/m`` below
``tau*``, with ``tau_lo = P_low/omega_e`` and ``tau_hi = tau_e,max(omega_e)`` (sec. 3.2).  So
``w = 1`` is the free 2-D search between the absolute limits and ``w = 0`` collapses every
gear's levels onto the RB point: the 1-D search along ``P_e* = const``.  ``tau*`` itself is
always a candidate.

Everything is one SX graph calling ``model.step`` once per column (and the battery Function
for ``U_oc``), so the physics stays in the model and a step costs one Function call.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..models.signature import MARGIN_NAMES

_CACHE: dict = {}

OUT_ROWS = ("tau_eR_nm", "engine_on", "fuel_kg", "p_batt_w", "battery_current_a", "p_batt_loss_w",
            "u_oc_v", "soc_next", "p_dyn_loss_w", "r_c")


@dataclass
class CandidateGrid:
    """A built candidate Function for one model.

    Attributes
    ----------
    model : Model
        The controller's internal model (BWD or EXT-BWD).
    n_side : int
        ``m``: torque levels on each side of the RB point (``L = 2 m + 1`` per gear).
    function : casadi.Function
        ``(x, v, p, p_batt_star_w, w, p_low_w) -> (cand[len(OUT_ROWS) x Nc], margins[12 x Nc],
        p_d_w[1 x n], omega_mg_radps[1 x n], tau_star_nm[1 x n])``.
    gear : ndarray of int, shape (Nc,)
        1-based gear of every column.
    engine_on : ndarray of int, shape (Nc,)
    """

    model: object
    n_side: int
    function: ca.Function
    gear: np.ndarray
    engine_on: np.ndarray

    @property
    def n_columns(self) -> int:
        return int(self.gear.size)

    @property
    def n_levels(self) -> int:
        return 2 * self.n_side + 1

    def __call__(self, x, v, p, p_batt_star_w: float, w: float, p_low_w: float) -> dict[str, np.ndarray]:
        """Evaluate every candidate; returns named rows (``OUT_ROWS``), ``margins``, ``p_d_w``,
        ``omega_mg_radps``, ``tau_star_nm``."""
        res = self.function(x, v, p, p_batt_star_w, w, p_low_w)
        cand = np.asarray(res[0])
        out = {name: cand[i] for i, name in enumerate(OUT_ROWS)}
        out["margins"] = np.asarray(res[1])
        out["p_d_w"] = np.asarray(res[2]).ravel()
        out["omega_mg_radps"] = np.asarray(res[3]).ravel()
        out["tau_star_nm"] = np.asarray(res[4]).ravel()
        return out


def candidate_grid(model, n_side: int) -> CandidateGrid:
    """Build (or fetch from a per-model cache) the candidate Function of ``model``."""
    key = (id(model), int(n_side))
    hit = _CACHE.get(key)
    if hit is not None and hit.model is model:
        return hit
    grid = _build(model, int(n_side))
    _CACHE[key] = grid
    return grid


def _build(model, m: int) -> CandidateGrid:
    n = model.n_gears
    comp = model.components
    levels = 2 * m + 1
    x = ca.SX.sym("x", model.nx)
    v = ca.SX.sym("v", 3)
    p = ca.SX.sym("p", len(model.signature.p))
    p_batt_star = ca.SX.sym("p_batt_star_w")
    w = ca.SX.sym("w")
    p_low = ca.SX.sym("p_low_w")
    soc = x[0]

    def column(tau, en, g):
        u = ca.vertcat(tau, en, ca.DM(np.eye(n)[g]))
        r = model.step(x=x, u=u, v=v, p=p)
        _, _, u_oc, _, _ = model.battery(soc, r["p_batt_w"])
        rows = [tau, en, r["fuel_kg"], r["p_batt_w"], r["battery_current_a"], r["p_batt_loss_w"],
                u_oc, r["x_next"][0], r["p_dyn_loss_w"], r["r_c"]]
        return ca.vertcat(*rows), r["margins"], r

    cols, margins, gears, ens = [], [], [], []
    p_d, omegas, tau_stars = [], [], []
    off = []
    for g in range(n):
        c, mg, r = column(ca.SX(0), 0.0, g)
        cols.append(c)
        margins.append(mg)
        gears.append(g + 1)
        ens.append(0)
        off.append(r)
    for g in range(n):
        omega = off[g]["omega_mg_radps"]
        pd = off[g]["tau_is_nm"] * omega  # eq. 3 demand from the model, never re-coded
        om = ca.fmax(omega, 1.0)
        hi = comp.engine_max_torque(omega)
        lo = ca.fmin(p_low / om, hi)
        tstar = ca.fmin(ca.fmax((pd + p_batt_star) / om, lo), hi)
        p_d.append(pd)
        omegas.append(omega)
        tau_stars.append(tstar)
        for j in range(-m, m + 1):
            if j < 0:
                tau = tstar - w * (tstar - lo) * (-j / m)
            elif j > 0:
                tau = tstar + w * (hi - tstar) * (j / m)
            else:
                tau = tstar
            c, mg, _ = column(tau, 1.0, g)
            cols.append(c)
            margins.append(mg)
            gears.append(g + 1)
            ens.append(1)
    f = ca.Function(f"ecms_candidates_{model.name.replace('-', '_')}_{m}",
                    [x, v, p, p_batt_star, w, p_low],
                    [ca.horzcat(*cols), ca.horzcat(*margins), ca.horzcat(*p_d), ca.horzcat(*omegas),
                     ca.horzcat(*tau_stars)],
                    ["x", "v", "p", "p_batt_star_w", "w", "p_low_w"],
                    ["cand", "margins", "p_d_w", "omega_mg_radps", "tau_star_nm"])
    assert len(MARGIN_NAMES) == f.size1_out(1)
    return CandidateGrid(model=model, n_side=m, function=f, gear=np.asarray(gears, dtype=int),
                         engine_on=np.asarray(ens, dtype=int))
